# 100 landmarks per network x 4 networks.
name: 100x4
landmarks_per_member: 100
num_members: 4
