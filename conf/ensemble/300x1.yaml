# 300 landmarks per network x 1 networks.
name: 300x1
landmarks_per_member: 300
num_members: 1
