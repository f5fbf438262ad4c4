# 400 landmarks per network x 1 networks.
name: 400x1
landmarks_per_member: 400
num_members: 1
