"""dclpose.objects: bringing your own objects (the training side; the ``train`` extra).

- :mod:`dclpose.objects.mesh_formats` — PLY, OBJ (+ MTL and texture), STL and glTF/GLB files ->
  the project's :class:`dclpose.core.ply.Mesh` in metres, with colours; centring on the bounding-box
  centre (the BOP convention), welding and a size check against the declared unit.
- :mod:`dclpose.objects.symmetry_detect` — proposes an object's discrete and continuous symmetries
  in ``models_info.json`` form (millimetres), each with its measured error, for a person to confirm.
- :mod:`dclpose.objects.pipeline` + :mod:`dclpose.objects.cli` — ``dclpose objects train MESHES_DIR
  --unit mm --out DIR``: checks and normalises the meshes, settles their symmetries, writes a BOP
  dataset of the demo objects plus the new ones, renders mixed training scenes and held-out test
  splits, evaluates the demo weights with the objects onboarded, fine-tunes from them, exports the
  result and reports per-object accuracy before and after; every stage resumable
  (``docs/OWN_OBJECTS.md``).

PLY files are read with numpy alone (:func:`dclpose.core.ply.read_ply`) and the symmetry search is
numpy only; OBJ, STL and glTF / GLB need trimesh (the ``train`` extra), imported only when such a
file is read.
"""
