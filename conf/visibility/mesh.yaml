# The paper's labels (section 3.3): a landmark is visible in an image iff it is in front of the camera, projects
# inside the image, the dense mesh depth along its ray agrees with its depth, and the mesh normal faces the camera.
source: mesh
file_suffix: _mesh
params: {}        # MeshVisibilityConfig fields (sldstar.visibility.mesh_visibility); {} = documented defaults
