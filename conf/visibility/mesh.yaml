# The paper's labels (section 3.3): a landmark is visible in an image iff it is in front of the camera, projects
# inside the image, the dense mesh depth along its ray agrees with its depth, and the mesh normal faces the camera.
source: mesh
file_suffix: _mesh
params:                       # sldstar.visibility.mesh_visibility.MeshVisibilityConfig
  min_depth_m: 0.1            # in front: camera-frame depth z > this (metres)
  depth_tolerance_m: 0.05     # |mesh depth - z| <= max(depth_tolerance_m, depth_tolerance_rel * z)  (metres)
  depth_tolerance_rel: 0.03   # (fraction of z)
  max_normal_angle_deg: 80.0  # angle between the mesh normal at the hit and the direction to the camera (degrees)
  margin_px: 0                # projection must be at least this far inside the image border (pixels)
