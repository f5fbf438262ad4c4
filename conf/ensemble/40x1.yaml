# 40 landmarks per network x 1 networks.
name: 40x1
landmarks_per_member: 40
num_members: 1
