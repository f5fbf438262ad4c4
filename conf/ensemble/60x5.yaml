# 60 landmarks per network x 5 networks.
name: 60x5
landmarks_per_member: 60
num_members: 5
