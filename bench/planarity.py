"""How flat the sample's flat faces came out (issue 16 item 2's baseline): the exported mesh mapped into
the truth frame (its stored transform, then the Sim(3) of the camera centres), each vertex assigned to
the true plane of its nearest truth triangle (within 1 % of the diagonal), and the RMS of its distance
to that plane, per plane of 1 cm^2 or more and over all of them, in % of the truth's diagonal; and the
same after a rigid best fit of those faces onto the true planes.

    python bench/planarity.py WORKSPACE TRUTH_TRANSFORMS.json TRUTH_MESH.ply [WORLD_MESH.ply]

WORLD_MESH.ply: measure that mesh (in the workspace's SfM frame, as fuse/tsdf_mesh.ply is) instead of the
exported mesh/mesh.ply.
"""
import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

from vision.cameras import load_transforms_json
from vision.geometry import apply_transform, umeyama_sim3

ws=Path(sys.argv[1]); truth_cams=Path(sys.argv[2]); truth_mesh=sys.argv[3]
if len(sys.argv) > 4:
    vw=np.asarray(o3d.io.read_triangle_mesh(sys.argv[4]).vertices)
else:
    info=json.loads((ws/"mesh"/"mesh.json").read_text())
    m=o3d.io.read_triangle_mesh(str(ws/"mesh"/"mesh.ply")); v=np.asarray(m.vertices)
    vw=apply_transform(np.linalg.inv(np.asarray(info["output_from_world"])), v)
cams={Path(c["name"]).name: np.asarray(c["c2w_world"])[:3,3] for c in json.loads((ws/"rays"/"cameras.json").read_text())}
tr={Path(f.name).name: f.c2w[:3,3] for f in load_transforms_json(truth_cams)}
common=sorted(set(cams)&set(tr)); s,R,t=umeyama_sim3(np.stack([cams[n] for n in common]), np.stack([tr[n] for n in common]))
vt=s*vw@R.T+t
T=o3d.io.read_triangle_mesh(truth_mesh); tv=np.asarray(T.vertices); tf=np.asarray(T.triangles)
n=np.cross(tv[tf[:,1]]-tv[tf[:,0]], tv[tf[:,2]]-tv[tf[:,0]]); area=np.linalg.norm(n,axis=1); n=n/area[:,None]
d=np.einsum("ij,ij->i", n, tv[tf[:,0]])
key=np.round(np.c_[n, d*1000], 2)
planes={}
for i,k in enumerate(map(tuple,key)): planes.setdefault(k,[]).append(i)
diag=np.linalg.norm(np.ptp(tv,0))
sc=o3d.t.geometry.RaycastingScene(); sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(T))
q=sc.compute_closest_points(o3d.core.Tensor(vt.astype(np.float32)))
pid=q["primitive_ids"].numpy(); dist=np.linalg.norm(q["points"].numpy()-vt,axis=1)
tot=[]; tot_own=[]; tot_flat=[]; tot_offset=[]; rows=[]; per=[]
for k,ids in planes.items():
    ids=np.array(ids); a=area[ids].sum()/2
    if a < 1e-4: continue   # planes under 1 cm^2
    sel=np.isin(pid, ids) & (dist < 0.01*diag)
    if sel.sum()<50: continue
    nn=np.array(k[:3]); dd=k[3]/1000
    r=vt[sel]@nn-dd
    # the split: scatter about the face's own best plane (roughness) and where that plane sits (its
    # offset from the true plane at the face's centroid, and its tilt)
    c=vt[sel].mean(0); nf=np.linalg.svd(vt[sel]-c, full_matrices=False)[2][2]; nf=nf if nf@nn>0 else -nf
    own=(vt[sel]-c)@nf
    # the same vertices dropped onto the face's own plane: what flattening alone could still reach
    flat=(vt[sel]-own[:,None]*nf)@nn-dd
    rows.append((k, int(sel.sum()), a*1e4, np.sqrt(np.mean(r**2))/diag*100, np.sqrt(np.mean(own**2))/diag*100,
                 (c@nn-dd)/diag*100, np.degrees(np.arccos(min(1.0, abs(nf@nn))))))
    tot.append(r); tot_own.append(own); tot_flat.append(flat); tot_offset.append(np.full(len(r), c@nn-dd)); per.append(r)
tot=np.concatenate(tot); tot_own=np.concatenate(tot_own); tot_flat=np.concatenate(tot_flat); tot_offset=np.concatenate(tot_offset)
for r in sorted(rows, key=lambda r:-r[2]):
    print("plane n=%s d=%.1f mm: %d verts, %.1f cm2, RMS %.3f %% diag (about its own fitted plane %.3f %%; that plane %+.3f %% off the true one, tilted %.2f deg)" % (np.round(r[0][:3],2), r[0][3], r[1], r[2], r[3], r[4], r[5], r[6]))
big=sorted(range(len(rows)), key=lambda i:-rows[i][2])[:6]
six=np.concatenate([per[i] for i in big])
print("the six largest faces: RMS %.3f %% of the diagonal; the others: RMS %.3f %%" % (
    np.sqrt(np.mean(six**2))/diag*100, np.sqrt(np.mean(np.concatenate([per[i] for i in range(len(rows)) if i not in big] or [np.zeros(1)])**2))/diag*100))
print("about their own fitted planes: RMS %.3f %% of the diagonal" % (np.sqrt(np.mean(tot_own**2))/diag*100))
print("every face perfectly flat on its own fitted plane (its offset and tilt kept): RMS %.3f %%; offsets alone: %.3f %%" % (
    np.sqrt(np.mean(tot_flat**2))/diag*100, np.sqrt(np.mean(tot_offset**2))/diag*100))

# the same faces after a rigid best fit onto the true planes (the camera centres' alignment refined, as
# Tanks and Temples refines its camera alignment by ICP): what is left is the mesh's shape, without where
# the SfM cameras' own error (their centres 0.14 mm off at the median) puts the whole of it
def assigned(p):
    q = sc.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    pid, dist = q["primitive_ids"].numpy(), np.linalg.norm(q["points"].numpy() - p, axis=1)
    out = []
    for k, ids in planes.items():
        ids = np.array(ids)
        if area[ids].sum() / 2 < 1e-4:
            continue
        sel = np.isin(pid, ids) & (dist < 0.01 * diag)
        if sel.sum() >= 50:
            out.append((sel, np.array(k[:3]), k[3] / 1000))
    return out


fit = vt.copy()
for _ in range(10):
    J, r = [], []
    for sel, nn, dd in assigned(fit):
        x = fit[sel]
        J.append(np.c_[np.cross(x, nn), np.tile(nn, (len(x), 1))])
        r.append(x @ nn - dd)
    step = np.linalg.lstsq(np.concatenate(J), -np.concatenate(r), rcond=None)[0]
    fit = fit @ o3d.geometry.get_rotation_matrix_from_axis_angle(step[:3]).T + step[3:]
    if np.linalg.norm(step[3:]) < 1e-7 and np.linalg.norm(step[:3]) < 1e-7:
        break
rigid = np.concatenate([fit[sel] @ nn - dd for sel, nn, dd in assigned(fit)])
moved = fit.mean(0) - vt.mean(0)
print("after a rigid best fit onto the true planes (moved %.3f, %.3f, %.3f mm): RMS %.3f %% of the diagonal" % (
    *(moved * 1000), np.sqrt(np.mean(rigid ** 2)) / diag * 100))
print("all planar faces: RMS %.3f %% of the diagonal (%.2f mm), %d vertices; diag %.1f mm" % (np.sqrt(np.mean(tot**2))/diag*100, np.sqrt(np.mean(tot**2))*1000, len(tot), diag*1000))
