# 20 landmarks per network x 4 networks.
name: 20x4
landmarks_per_member: 20
num_members: 4
