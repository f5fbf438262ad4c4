# 125 landmarks per network x 12 networks.
name: 125x12
landmarks_per_member: 125
num_members: 12
