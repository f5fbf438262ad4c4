# 125 landmarks per network x 6 networks.
name: 125x6
landmarks_per_member: 125
num_members: 6
