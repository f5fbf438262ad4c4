# 25 landmarks per network x 8 networks.
name: 25x8
landmarks_per_member: 25
num_members: 8
member: null          # null: train every member in this job; k: train member k only (spread over a launcher)
inference: sequential # sequential (low memory) | batched (all members as one computation)
