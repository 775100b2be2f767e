"""The mesh stage's configuration: the ``mesh`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from stages.base import not_in_key


@dataclass
class PlanesConfig:
    """mesh.planes: where the object is flat, the mesh is made flat (stages/mesh/planes/)."""

    flatten: bool = False
    """Find the mesh's planar regions and snap their vertices onto the fitted planes (where two or three
    meet, onto their edge or corner), before the solid re-extraction; per region the RMS distance from
    its plane before and after goes into mesh.json (``cleanup.planes``). ``--cad`` turns it on."""
    tolerance_voxels: float = 1.5
    """A face belongs to a plane when its corners are within this many fusion voxels of it ..."""
    max_angle_deg: float = 30.0
    """... and its normal within this angle of the plane's."""
    min_area_fraction: float = 0.01
    """Planar regions smaller than this fraction of the mesh's area are left alone."""
    square_deg: float = 1.0
    """With ``flatten``, when the cleanup's frame is levelled by a ground (the marker plane or a
    flat open rim): a plane within this angle (degrees) of upright is made exactly upright, of level exactly
    level, and an upright one within this angle of parallel or square to the sides (their area-weighted
    median azimuth) is turned onto them, after which the photos only move it (0: never;
    docs/decisions.md: mesh.planes.square_deg)."""
    square_photo_deg: float = 3.0
    """... and a plane the photos placed within this wider angle (degrees) of square (level, or upright
    and parallel or square to the sides) is squared when they score the square plane no more than
    ``square_photo_ncc`` under the placed one (0: never): a dark wall's lean can be beyond what the
    photos can judge (docs/decisions.md: mesh.planes.square_photo_deg)."""
    square_photo_ncc: float = 0.001
    """The NCC (mean over the view pairs, on the same pixels) that squaring a plane may lose: 0 squares
    only where the photos score the square plane as well; larger squares real drafts too
    (docs/decisions.md: mesh.planes.square_photo_ncc)."""
    relief_voxels: float = 6.0
    """Relief up to this many fusion voxels high that the snap of a plane the photos placed left, and
    that the plane's region encloses (a lump fused onto a face), is tested by the photos: carried
    between the views at the mesh's depth and at the plane's (planes.photos.relief_seen), it is snapped
    onto the plane when the plane scores no more than ``relief_photo_ncc`` under the relief (0:
    not tested)."""
    relief_photo_ncc: float = 0.0
    """The NCC the plane may score under a relief's own surface, and the relief still be snapped."""
    from_points: bool = True
    """With ``flatten``: each region's plane is refitted to the SfM points on it (within
    ``mesh.ground_band_voxels`` of it and inside the region, then 3 robust sigmas about their median; 20 points
    at least), along the mesh's own normal: the fused surface of a flat face sits a fraction of a voxel
    inside the true one (docs/decisions.md: mesh.planes.from_points)."""
    snap_passes: int = 3
    """With ``flatten`` and ``mesh.solid_remesh``: how many times planes are found and snapped, each
    pass followed by the re-extraction (1: once, before it). The first pass finds the faces the fused
    surface shows; the later ones find the rest on a smoother surface and place them by the photos on
    cleaner regions. A pass after one where the photos placed no plane is not run: it would change
    nothing (docs/decisions.md: mesh.planes.snap_passes)."""
    photometric: bool = True
    """With ``flatten``: each region's plane is then moved and turned to where the photos agree on
    it best (every view pair that sees it carried through the plane and compared, stages/mesh/
    planes/photos.py); a region the photos cannot judge keeps its plane. It places faces the radiance
    field saw badly (docs/decisions.md: mesh.planes.photometric)."""
    photo_reach: float = 2.0
    """How far the snap of a plane the photos placed reaches: the vertices within this many times the
    plane tolerance of it, joined to its region. A rough face strays further than the tolerance its plane
    was found with; relief lower than this on such a face is flattened (docs/decisions.md:
    mesh.planes.photo_reach)."""
    photo_span_voxels: float = 3.0
    """The offsets that photometric placement tries: up to this many fusion voxels either side."""
    photo_tilt_deg: float = 8.0
    """The turns it tries, in degrees: up to this either side, in whole degrees and then quarters (about
    the vertical for a squared upright plane; a squared level one is not turned; docs/decisions.md:
    mesh.planes.photo_tilt_deg)."""


TEXTURE_SIZE_LIMIT = 8192
"""The largest atlas side mesh.texture.texture_size may ask for: 8192^2 RGB is 200 MB in memory and
beyond what many viewers load."""


@dataclass
class TextureConfig:
    """mesh.texture: the textured copy beside the vertex-coloured files (stages/mesh/texture.py)."""

    enabled: bool = True
    """Write OUT/mesh/textured/ (mesh.obj + mesh.mtl + mesh_albedo.png, and mesh.glb) from the photos."""
    texture_size: int = 4096
    """The atlas's largest side in texels: the side is the power of two that gives each face about the
    pixels its best photo has of it, capped here (at most 8192, checked when the config loads)."""
    charts_per_mesh: int = 1000
    """xatlas charts are capped at 1/this of the mesh's area: many small charts unwrap in seconds where
    a few large ones took a minute on a 200 k-face mesh."""
    source: Literal["photos", "field"] = "photos"
    """Where the texels' colours come from: 'photos' (the views that see each texel, blended), or
    'field' (the trained radiance field rendered along each texel's inward normal, as nerfstudio's
    exporter does; the photos' colour where the field has no surface there; docs/decisions.md:
    mesh.texture.source)."""
    view_power: float = 2.0
    """Each view's weight at a texel (photo pixels per unit of surface) is raised to this power before
    the views are blended: larger takes the best view alone (sharper, harder seams)."""
    exposure_match: bool = True
    """One brightness gain per photo, matched to the views' consensus on the surface, before blending."""
    judge: bool = True
    """Also bake from the training views alone and score that atlas, the vertex colours and the field on
    the held-out photos' pixels the mesh covers (mesh.json ``texture.holdout``)."""

    def __post_init__(self):
        if not 16 <= self.texture_size <= TEXTURE_SIZE_LIMIT:
            raise ValueError(f"texture_size {self.texture_size} is outside 16 .. {TEXTURE_SIZE_LIMIT} texels")


@dataclass
class MeshConfig:
    units: Literal["m", "cm", "mm"] = "mm"
    """Units of the exported mesh when a metric scale is known: 'm', 'cm' or 'mm'."""
    min_component_fraction: float = 0.02
    """Disconnected pieces with fewer faces than this fraction of the largest piece are removed."""
    max_hole_edges: int = 5000
    """Holes bounded by at most this many edges are closed (the default closes the unseen underside
    of an object on a table, so that the mesh is watertight; lower it for open scenes)."""
    close_to_ground: bool = True
    """When the marker plane (or the surface's own flat rim) gives the ground: close the open underside
    down onto it (each rim joined straight down to its footprint's outline, the ground triangulated
    between the outer rim and any through-hole the masks see through) instead of capping each boundary
    loop on its own."""
    closing: Literal["auto", "holes", "poisson"] = "auto"
    """How the fused surface is made closed: 'poisson' (a screened Poisson surface through it, smooth
    where no camera saw), 'holes' (each hole capped, up to ``max_hole_edges`` edges), or 'auto': onto
    the ground when markers give it, or when the fused surface's largest open rim is flat with every
    camera above it (the object stood on something: `levelled_by: rim plane`), Poisson when the cameras
    surround the object, holes otherwise (an open scene seen from one side)."""
    poisson_trim_voxels: float = 0.0
    """With Poisson closing: its faces farther than this many fusion voxels from every fused vertex are cut
    out and the holes capped instead (0: keep Poisson's smooth dome over what no camera saw)."""
    ground_rim_voxels: float = 5.0
    """A boundary loop that comes within this many TSDF voxels of the ground is the underside's rim."""
    smooth_steps: int = 0
    """Taubin smoothing iterations (0: none)."""
    max_faces: int = 200000
    """Decimate (quadric edge collapse) to at most this many faces (0: never)."""
    solid_remesh: bool = True
    """A closed mesh is re-extracted as the boundary of the volume it encloses (inside by ray parity,
    marching cubes): the ground closing's walls and Poisson's folds can cross the surface, and a CAD
    kernel refuses an STL with crossing faces (FreeCAD: "not a solid")."""
    solid_cell_voxels: float = 1.0
    """Grid cell of that re-extraction, in fusion voxels (coarser when ``max_faces`` needs it)."""
    despike_angle_deg: float = 180.0
    """A vertex whose faces' corner angles there sum to less than this (a needle tip or a pit, sharper than
    any corner a fused voxel surface resolves: a cube's corner sums 270) is moved to the centroid of its
    neighbours, after the rest of the cleanup (0: never; docs/decisions.md: mesh.despike_angle_deg)."""
    planes: PlanesConfig = field(default_factory=PlanesConfig)
    """Planar regions found and snapped flat (mesh.planes.flatten; ``--cad`` turns it on), their keys."""
    texture: TextureConfig = field(default_factory=TextureConfig)
    """The textured copy (mesh.texture.enabled), its keys."""
    target_faces: int = 0
    """Beside the full mesh, a decimated one for CAD with about this many faces (mesh_cad.stl / .ply;
    quadric edge collapse keeping boundaries, normals and topology), and its deviation from the full mesh
    in mesh.json (0: none; ``--cad`` sets 20000 and ``planes.flatten``)."""
    step_plane_tolerance: float = 1e-4
    """mesh.step: the CAD mesh's planar regions (flat within this fraction of its diagonal) are written as
    one B-rep face each instead of their triangles (0: triangles only; docs/decisions.md:
    mesh.step_plane_tolerance)."""
    level: bool = True
    """Level the mesh: the marker/ground plane (when found) becomes z = 0, else principal axes."""
    frame: Literal["auto", "input", "levelled"] = "auto"
    """The exported files' frame: 'input' keeps the frame of the cameras given with --poses (metres, then
    ``units``: the mesh lies where the user's cameras and CAD models are), 'levelled' the frame of
    ``level``; 'auto': input with --poses, levelled without. 'input' without --poses is refused before
    any stage runs."""
    marker_dictionary: str = "DICT_4X4_50"
    """ArUco dictionary of the scale markers (cv2.aruco name)."""
    marker_size_mm: float = 0.0
    """Side of the printed ArUco markers in mm (0: do not use markers for scale)."""
    marker_min_views: int = 2
    """A marker must be detected in this many views to be triangulated."""
    ground_from_points: bool = True
    """The marker plane is refined by the SfM points on the ground around it (within
    ``ground_band_voxels`` fusion voxels, then 3 robust sigmas): markers seen at a grazing angle can tilt
    or shift it. Kept as the markers give it when fewer than 100 points lie there (docs/decisions.md:
    mesh.ground_from_points)."""
    ground_band_voxels: float = 3.0
    """The first band, in fusion voxels, of that fit (and of ``planes.from_points``'s)."""
    known_distance_mm: float = 0.0
    """A known distance between the two markers named in ``known_distance_ids``, or between the two
    points given by ``known_distance_points`` (0: unused)."""
    known_distance_ids: list[int] = field(default_factory=list)
    known_distance_points: list = field(default_factory=list)
    """Two points, each seen in two or more photos: [[[photo, u, v], [photo, u, v]], [[...], [...]]], with
    u, v in the original photo's pixels as an image viewer shows them (origin at the top-left corner)."""
    evaluation_threshold: float = not_in_key(0.0)
    """F-score threshold in the reference's units (0: 1 % of the reference's bounding-box diagonal)."""
    evaluation_crop_margin: float = not_in_key(0.05)
    """Against a reference point cloud (the object alone), accuracy counts only the mesh inside the
    reference's box grown by this fraction of its diagonal (DTU / Tanks and Temples practice)."""
