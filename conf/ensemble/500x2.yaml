# 500 landmarks per network x 2 networks.
name: 500x2
landmarks_per_member: 500
num_members: 2
