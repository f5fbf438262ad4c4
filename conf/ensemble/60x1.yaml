# 60 landmarks per network x 1 networks.
name: 60x1
landmarks_per_member: 60
num_members: 1
