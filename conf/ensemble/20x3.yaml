# 20 landmarks per network x 3 networks.
name: 20x3
landmarks_per_member: 20
num_members: 3
