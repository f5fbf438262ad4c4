# 100 landmarks per network x 1 networks.
name: 100x1
landmarks_per_member: 100
num_members: 1
