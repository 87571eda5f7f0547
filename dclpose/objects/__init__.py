"""dclpose.objects: bringing your own objects (the training side; the ``train`` extra).

- :mod:`dclpose.objects.mesh_formats` — PLY, OBJ (+ MTL and texture), STL and glTF/GLB files ->
  the project's :class:`dclpose.core.ply.Mesh` in metres, with colours; centring on the bounding-box
  centre (the BOP convention), welding and a size check against the declared unit.
- :mod:`dclpose.objects.symmetry_detect` — proposes an object's discrete and continuous symmetries
  in ``models_info.json`` form (millimetres), each with its measured error, for a person to confirm.

PLY files are read with numpy alone (:func:`dclpose.core.ply.read_ply`) and the symmetry search is
numpy only; OBJ, STL and glTF / GLB need trimesh (the ``train`` extra), imported only when such a
file is read.
"""
