# Weighted pose estimation (paper section 3.2): prune detections with peak v <= detection_threshold,
# weights w = v^e, PROSAC with matches sorted by w, then our weighted robust refinement.
# Every key except the detection_* / window ones is a field of sldstar.localization.solver.SolverConfig.
detection_threshold: 0.3
detection_method: window     # window: weighted mean in a window x window patch at the peak (paper); global_centroid: official
window: 17                   # heatmap cells
# input scales whose detections refine each detection's position (the native input decides what is detected):
# [] = the native input only (paper); [1.25, 1.5] runs the networks 5-9 times as long per query image on a CPU
# (sldstar.localization.detections, "Refinement across input scales")
refine_scales: []
# input scales whose detections apart from the native ones join the matches as further candidates of their landmarks,
# RANSAC choosing among them: [] = none (paper); [0.75, 1.25, 1.5] (the quickstart's) far from the training views
# (sldstar.localization.detections, "Candidates across input scales")
candidate_scales: []
method: prosac               # prosac | poselib (optional package) | official
weight_exponent: 2.0         # e in w = v^e; 0 = unweighted (paper Table 3)
ransac_threshold_px: 4.0     # inlier threshold, pixels of the network input image
ransac_threshold_deg: null   # if set, an angular threshold instead (degrees)
ransac_iterations: 10000
confidence: 0.9999
# one robust estimation per sampler, each refined, the pose with the most inliers kept: [prosac] (paper) or
# [prosac, uniform], a second, plain RANSAC that samples past confident false detections agreeing with each other
# (sldstar.localization.solver; the quickstart's and cpu_reference's: conf/experiment/quickstart.yaml)
ransac_samplers: [prosac]
ransac_local_optimization: false  # USAC's own local optimisation (slower; our refinement follows anyway)
refine: true
refine_loss: huber           # huber | cauchy | l2
refine_scale_px: 2.0
refine_iterations: 20
# before the rounds at the RANSAC threshold, re-select the inliers at these multiples of it (widest first) and refine:
# a minimal-sample pose that fits only the far landmarks finds the near ones again; [] = the rounds alone
refine_threshold_factors: [4.0, 3.0, 2.0, 1.5]
min_detections: 4
seed: 0
# The official baseline (method: official): 125 hypotheses, 1 - cos tolerance 1e-3, Huber f_scale 1e-3.
official_iterations: 125
official_cos_tolerance: 1.0e-3
official_huber_scale: 1.0e-3
