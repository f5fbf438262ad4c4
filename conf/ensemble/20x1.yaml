# 20 landmarks per network x 1 networks.
name: 20x1
landmarks_per_member: 20
num_members: 1
