# 50 landmarks per network x 2 networks.
name: 50x2
landmarks_per_member: 50
num_members: 2
