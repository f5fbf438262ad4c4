# 20 landmarks per network x 2 networks.
name: 20x2
landmarks_per_member: 20
num_members: 2
