# 30 landmarks per network x 1 networks.
name: 30x1
landmarks_per_member: 30
num_members: 1
