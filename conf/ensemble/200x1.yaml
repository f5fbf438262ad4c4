# 200 landmarks per network x 1 networks.
name: 200x1
landmarks_per_member: 200
num_members: 1
