"""Flat where the object is flat (mesh.planes.flatten), in the order the mesh stage runs it:
find.py (planar regions of the mesh), square.py (squared in a levelled frame), photos.py (placed where
the photos agree), snap.py (the vertices snapped onto them, edges and corners kept sharp) and passes.py
(find and snap again after each re-extraction as a solid)."""
