# 600 landmarks per network x 1 networks.
name: 600x1
landmarks_per_member: 600
num_members: 1
