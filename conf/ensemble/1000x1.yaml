# 1000 landmarks per network x 1 networks.
name: 1000x1
landmarks_per_member: 1000
num_members: 1
