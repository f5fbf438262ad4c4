# 25 landmarks per network x 6 networks.
name: 25x6
landmarks_per_member: 25
num_members: 6
