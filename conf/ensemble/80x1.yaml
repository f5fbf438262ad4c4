# 80 landmarks per network x 1 networks.
name: 80x1
landmarks_per_member: 80
num_members: 1
member: null          # null: train every member in this job; k: train member k only (spread over a launcher)
inference: sequential # sequential (low memory) | batched (all members as one computation)
