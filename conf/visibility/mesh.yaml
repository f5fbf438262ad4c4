# The paper's labels (section 3.3): a landmark is visible in an image iff it is in front of the camera, projects
# inside the image, the dense mesh depth along its ray agrees with its depth, and the mesh normal faces the camera.
source: mesh
file_suffix: _mesh
params:                       # sldstar.visibility.mesh_visibility.MeshVisibilityConfig
  min_depth_m: 0.1            # in front: camera-frame depth z > this (metres)
  # |mesh depth - z| <= max(depth_tolerance_m, depth_tolerance_rel * z). 3 cm / 2 % is about the fused mesh's own
  # accuracy (median 1.5-2 cm on the synthetic scenes); looser lets near occluders through, tighter loses recall.
  depth_tolerance_m: 0.03     # (metres)
  depth_tolerance_rel: 0.02   # (fraction of z)
  max_normal_angle_deg: 80.0  # angle between the mesh normal at the hit and the direction to the camera (degrees)
  margin_px: 0                # projection must be at least this far inside the image border (pixels)
