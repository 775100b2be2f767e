"""What FreeCAD makes of our CAD files (issue 16's target): run by FreeCAD's own interpreter,

    FC_STL=OUT/mesh/mesh_cad.stl FC_STEP=OUT/mesh/mesh.step FC_OUT=result.json freecadcmd bench/freecad_check.py

The STL goes the usual CAD user's way to a solid (Mesh -> Part.Shape.makeShapeFromMesh -> sewn shell ->
Part.makeSolid) and is checked with the kernel's own isValid(); the STEP file is read with Part.read.
Each with its seconds. bench/cad.py runs this for the sample and a robovision capture."""
import json
import os
import time

import FreeCAD  # noqa: F401  (freecadcmd provides it)
import Mesh
import Part

out = {"freecad": ".".join(FreeCAD.Version()[:3])}
stl = os.environ.get("FC_STL")
if stl:
    t = time.perf_counter()
    mesh = Mesh.Mesh(stl)
    r = {"faces": int(mesh.CountFacets), "mesh_is_solid": bool(mesh.isSolid()),
         "mesh_non_manifolds": bool(mesh.hasNonManifolds()), "mesh_self_intersections": bool(mesh.hasSelfIntersections())}
    shape = Part.Shape()
    shape.makeShapeFromMesh(mesh.Topology, 0.05)
    shell = Part.Shell(shape.Faces) if not shape.Shells else shape.Shells[0]
    solid = Part.makeSolid(shell)
    r.update({"solid_valid": bool(solid.isValid()), "solids": len(solid.Solids),
              "volume": float(solid.Volume), "seconds": round(time.perf_counter() - t, 2)})
    out["stl"] = r
step = os.environ.get("FC_STEP")
if step:
    t = time.perf_counter()
    shape = Part.read(step)
    out["step"] = {"valid": bool(shape.isValid()), "solids": len(shape.Solids), "faces": len(shape.Faces),
                   "volume": float(shape.Volume), "seconds": round(time.perf_counter() - t, 2)}
with open(os.environ.get("FC_OUT", "freecad_check.json"), "w") as fh:
    json.dump(out, fh, indent=1)
