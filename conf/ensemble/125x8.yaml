# 125 landmarks per network x 8 networks.
name: 125x8
landmarks_per_member: 125
num_members: 8
