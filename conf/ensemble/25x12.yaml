# 25 landmarks per network x 12 networks.
name: 25x12
landmarks_per_member: 25
num_members: 12
