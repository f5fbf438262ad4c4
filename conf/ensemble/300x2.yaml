# 300 landmarks per network x 2 networks.
name: 300x2
landmarks_per_member: 300
num_members: 2
