# How the first a*b ordered landmarks are split over the b networks (paper section 3.4).
criterion: random
seed: ${seed}
