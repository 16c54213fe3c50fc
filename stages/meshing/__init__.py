"""From a trained SDF to a clean coloured mesh: isosurface extraction and clean-up (extraction), each
object's mesh from the reconstruction (object_meshes), and the params (params)."""
