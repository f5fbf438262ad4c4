# 25 landmarks per network x 8 networks.
name: 25x8
landmarks_per_member: 25
num_members: 8
