# 100 landmarks per network x 3 networks.
name: 100x3
landmarks_per_member: 100
num_members: 3
