# 20 landmarks per network x 3 networks.
name: 20x3
landmarks_per_member: 20
num_members: 3
member: null          # null: train every member in this job; k: train member k only (spread over a launcher)
inference: sequential # sequential (low memory) | batched (all members as one computation)
