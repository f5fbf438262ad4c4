# 150 landmarks per network x 2 networks.
name: 150x2
landmarks_per_member: 150
num_members: 2
