# 80 landmarks per network x 1 networks.
name: 80x1
landmarks_per_member: 80
num_members: 1
