# 30 landmarks per network x 2 networks.
name: 30x2
landmarks_per_member: 30
num_members: 2
