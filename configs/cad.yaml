# What `--cad` sets, each key unless the user set it with --set: a decimated copy that a CAD kernel
# turns into a solid in seconds (the full mesh took FreeCAD 629 s), and planar regions snapped flat
# (one B-rep face each in mesh.step). See docs/decisions.md#cad-preset.
mesh:
  target_faces: 20000
  planes:
    flatten: true
