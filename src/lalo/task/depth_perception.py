"""Geometric box detection and 6D pose from one depth image (no learned weights; paper §III-E's role).

:class:`DepthBoxEstimator` (a :class:`~lalo.task.perception.BoxPoseEstimator`):

1. back-project the depth image to world points (``obs.T_world_camera``, ``obs.intrinsics``) and estimate
   per-pixel normals from the organized cloud (smoothed; none across depth edges, found by the second
   difference of 1/z, which is affine in the pixel coordinates on a plane);
2. extract planes by normal-guided RANSAC (hypothesis = a pixel's point and normal, inliers = near the
   plane, the distance growing as depth^2, with an agreeing normal; least-squares refit); each
   image-connected segment gets its own plane and is region-grown on it, then over its edge pixels;
3. test every segment against the faces of the known box: its bounding rectangle (rotating calipers;
   vertical faces keep one edge vertical; thin strips of crossing planes trimmed off) must be a
   ``k1 x k2`` tiling of a box face (identical boxes touching on a pallet merge into one planar segment)
   and fill that rectangle. Horizontal planes that fail - the floor, the rack shelf, the pallet top -
   are the support planes and are dropped; a segment cut by the image border proposes nothing (its
   rectangle is not the face's);
4. each face tile proposes a box (centre = tile centre - normal x half the box edge along it); proposals
   of the same box (its top and front faces) merge; point-to-plane ICP against the box model refines it;
5. score = ICP inlier fraction x visibility (of the box's camera-facing faces, projected into the depth
   image, the part the image confirms among the parts it can judge: not occluded by something nearer);
   boxes reaching below the floor (the lowest height where horizontal support segments add up to more
   than 1 m^2) are dropped;
   detections at or above ``min_score`` are ordered by the target rule
   (:func:`~lalo.task.perception.order_by_rule`), or, with ``track=True``, the one nearest the previous
   target first (re-estimation as the box moves).

Poses are returned in the canonical frame of :func:`~lalo.task.boxes.canonical_box_pose` (z up, x away
from the camera, the nominal edge order kept when the box allows it).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

from lalo.task.boxes import BOX_SIZE, canonical_box_pose
from lalo.task.perception import BoxDetection, CameraObservation, TARGET_RULES, order_by_rule, validate_observation

__all__ = ["DepthBoxEstimatorConfig", "DepthBoxEstimator", "BoxFit"]

_UP = np.array([0.0, 0.0, 1.0])
_EDGE_Q = 0.003  # face extents from these quantiles of the points (a few stray edge pixels do not count)


@dataclasses.dataclass(frozen=True)
class DepthBoxEstimatorConfig:
    box_size: tuple[float, float, float] = BOX_SIZE  # full edge lengths (m) of the (identical) boxes
    target: str = "nearest"            # nearest | leftmost | rightmost | topmost | score
    min_range: float = 0.25            # m; depth outside [min_range, max_range] is ignored
    max_range: float = 4.0
    normal_window: int = 3             # px; box filter of the cloud before normals (noise)
    normal_step: int = 2               # px; normals from central differences over +-normal_step
    jump_rel: float = 0.02             # |second difference of 1/z over +-normal_step| > jump_rel / z = an edge
    plane_tol: float = 0.008           # m; RANSAC inlier distance at the camera ...
    plane_tol_z2: float = 0.003        # ... plus this x depth^2 (stereo depth noise grows as z^2)
    normal_tol_deg: float = 25.0       # RANSAC inlier normal agreement
    ransac_hypotheses: int = 80
    ransac_sample: int = 4000          # points scored per hypothesis
    max_planes: int = 24
    min_face_pixels: int = 30          # smallest face segment (pixels) considered
    reference_width: int = 320         # the pixel sizes above are for this image width; they scale with it
    size_tol: float = 0.04             # m; |measured edge - k x box edge| allowed (a whole k-box edge)
    max_tiles: int = 4                 # boxes merged along one edge of a planar segment
    min_fill: float = 0.7              # segment area / its bounding rectangle
    icp_iters: int = 12
    min_score: float = 0.5
    track: bool = False                # keep the previous target (nearest detection within track_gate)
    track_gate: float = 0.2            # m
    seed: int = 0

    def __post_init__(self) -> None:
        if self.target not in TARGET_RULES:
            raise ValueError(f"unknown target rule {self.target!r}; known: {TARGET_RULES}")
        if len(self.box_size) != 3 or min(self.box_size) <= 0:
            raise ValueError(f"box_size must be 3 positive edge lengths, got {self.box_size}")
        if not 0 < self.min_range < self.max_range:
            raise ValueError(f"need 0 < min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.normal_window < 1 or self.normal_window % 2 == 0:
            raise ValueError(f"normal_window must be an odd number >= 1, got {self.normal_window}")


@dataclasses.dataclass
class _Face:
    """One planar segment: pixels (flat indices), its plane and rectangle."""

    idx: np.ndarray
    normal: np.ndarray       # unit, towards the camera
    centre: np.ndarray       # rectangle centre (world)
    axes: np.ndarray         # [2, 3] rectangle edge directions
    lengths: np.ndarray      # [2] edge lengths (m)
    area: float
    support: bool = False
    truncated: bool = False  # touches the image border


@dataclasses.dataclass
class BoxFit:
    """One fitted box (diagnostics; :meth:`DepthBoxEstimator.fit` returns them)."""

    T_world_box: np.ndarray
    size: tuple[float, float, float]
    score: float
    inlier_fraction: float   # of its points within 2 x the plane tolerance of the fitted box's surface
    visibility: float        # of its camera-facing surface, the part the depth image confirms (see _visibility)
    num_points: int
    num_faces: int


class DepthBoxEstimator:
    """Identical boxes from a depth image: planes -> box faces -> box poses (see the module docstring)."""

    def __init__(self, cfg: DepthBoxEstimatorConfig = DepthBoxEstimatorConfig()):
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.seed)
        self._last_target: np.ndarray | None = None
        self.last_faces: list[_Face] = []   # the planar segments of the last call (diagnostics)
        self.last_fits: list[BoxFit] = []

    def reset(self) -> None:
        """Forget the tracked target."""
        self._last_target = None

    # ------------------------------------------------------------------ interface
    def estimate(self, obs: CameraObservation) -> list[BoxDetection]:
        fits = [f for f in self.fit(obs) if f.score >= self.cfg.min_score]
        dets = [BoxDetection(T_world_box=f.T_world_box, score=f.score, size=f.size) for f in fits]
        dets = order_by_rule(dets, self.cfg.target, obs.T_world_camera)
        if self.cfg.track and self._last_target is not None and dets:
            d = [np.linalg.norm(x.T_world_box[:3, 3] - self._last_target) for x in dets]
            i = int(np.argmin(d))
            if d[i] <= self.cfg.track_gate:
                dets.insert(0, dets.pop(i))
        if dets:
            self._last_target = dets[0].T_world_box[:3, 3].copy()
        return dets

    # ------------------------------------------------------------------ pipeline
    def fit(self, obs: CameraObservation) -> list[BoxFit]:
        """All box fits of one frame (unordered, unthresholded)."""
        validate_observation(obs, need_depth=True)
        depth = np.asarray(obs.depth, dtype=np.float64)
        k = max(1, round(depth.shape[1] / self.cfg.reference_width))
        self._c = cfg = dataclasses.replace(self.cfg, normal_window=2 * (self.cfg.normal_window // 2 * k) + 1,
                                            normal_step=self.cfg.normal_step * k,
                                            min_face_pixels=self.cfg.min_face_pixels * k * k)
        self._depth = np.where((depth >= cfg.min_range) & (depth <= cfg.max_range), depth, 0.0)
        H, W = depth.shape
        K = np.asarray(obs.intrinsics, dtype=np.float64)
        T = np.asarray(obs.T_world_camera, dtype=np.float64)
        valid = (depth >= cfg.min_range) & (depth <= cfg.max_range)
        self.last_faces, self.last_fits = [], []
        if valid.sum() < cfg.min_face_pixels:
            return []
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        pc = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
        pw = pc @ T[:3, :3].T + T[:3, 3]
        normals, nvalid = self._normals(pw, depth, valid, T[:3, 3])
        cam = T[:3, 3]
        # pixel footprint area on a plane facing the ray: (z / f)^2
        pix_area = (depth / K[0, 0]) * (depth / K[1, 1])
        step = np.zeros((H, W, 2, 3))  # world step to the next pixel along u and along v
        step[:, :-1, 0] = pw[:, 1:] - pw[:, :-1]
        step[:-1, :, 1] = pw[1:] - pw[:-1]
        self._step = step.reshape(-1, 2, 3)
        faces = self._planes(pw.reshape(-1, 3), normals.reshape(-1, 3), nvalid.reshape(-1), valid.reshape(-1),
                             pix_area.reshape(-1), cam, (H, W), depth.reshape(-1))
        self.last_faces = faces
        proposals = []
        for f in faces:
            proposals += self._proposals(f, pw.reshape(-1, 3))
        # the floor: the lowest height where horizontal support segments (the floor is cut into pieces by
        # whatever stands on it) add up to more than 1 m^2; no box reaches below it
        area_at: dict[int, float] = {}
        for f in faces:
            if f.support and f.normal @ _UP > 0.95:
                key = int(round(f.centre[2] / 0.02))
                area_at[key] = area_at.get(key, 0.0) + f.area
        floors = [0.02 * k for k, a in area_at.items() if a > 1.0]
        floor_z = min(floors) if floors else -np.inf
        fits = []
        for group in _merge(proposals, 0.5 * min(cfg.box_size)):
            fit = self._refine(group, pw.reshape(-1, 3), cam, K, T)
            if fit is not None and fit.T_world_box[2, 3] - fit.size[2] / 2 > floor_z - 0.03:
                fits.append(fit)
        fits = _suppress(fits, 0.5 * min(cfg.box_size))
        self.last_fits = fits
        return fits

    def _normals(self, pw: np.ndarray, depth: np.ndarray, valid: np.ndarray, cam: np.ndarray):
        w = self._c.normal_window
        vf = valid.astype(np.float64)
        cnt = ndimage.uniform_filter(vf, w, mode="constant")
        sm = np.stack([ndimage.uniform_filter(pw[..., i] * vf, w, mode="constant") for i in range(3)], -1)
        sm = sm / np.maximum(cnt, 1e-9)[..., None]
        # 1/z is affine in (u, v) on a plane: a large second difference of 1/z marks a depth edge
        inv = np.where(valid, 1.0 / np.maximum(depth, 1e-9), 0.0)
        inv = ndimage.uniform_filter(inv, w, mode="constant") / np.maximum(cnt, 1e-9)
        smooth = valid & (cnt > 0.99)
        r = self._c.normal_step
        for axis in (0, 1):
            a, b = np.roll(inv, r, axis), np.roll(inv, -r, axis)
            va, vb = np.roll(valid, r, axis), np.roll(valid, -r, axis)
            smooth &= va & vb & (np.abs(a - 2 * inv + b) < self._c.jump_rel * inv)
        dx = np.zeros_like(sm)
        dy = np.zeros_like(sm)
        dx[:, r:-r] = sm[:, 2 * r:] - sm[:, :-2 * r]
        dy[r:-r, :] = sm[2 * r:, :] - sm[:-2 * r, :]
        ok = np.zeros_like(valid)
        ok[r:-r, r:-r] = (smooth[r:-r, 2 * r:] & smooth[r:-r, :-2 * r] & smooth[2 * r:, r:-r] & smooth[:-2 * r, r:-r]
                          & smooth[r:-r, r:-r])
        n = np.cross(dx, dy)
        nn = np.linalg.norm(n, axis=-1)
        ok &= nn > 1e-12
        n = n / np.maximum(nn, 1e-12)[..., None]
        flip = np.einsum("hwi,hwi->hw", n, cam - pw) < 0
        n[flip] *= -1
        return n, ok

    def _planes(self, P, N, nvalid, valid, pix_area, cam, shape, Z) -> list[_Face]:
        cfg = self._c
        H, W = shape
        cos_n = math.cos(math.radians(cfg.normal_tol_deg))
        tol = cfg.plane_tol + cfg.plane_tol_z2 * Z**2          # per pixel
        PT, NT = np.ascontiguousarray(P.T), np.ascontiguousarray(N.T)  # [3, n] for _dot
        free = nvalid.copy()   # RANSAC candidates: pixels with a normal, not yet spent on a plane
        claimed = ~valid       # pixels of a face (or without depth)
        faces: list[_Face] = []
        struct = np.ones((3, 3), bool)
        grow_px = cfg.normal_window // 2 + cfg.normal_step + 2
        for _ in range(cfg.max_planes):
            cand = np.flatnonzero(free)
            if cand.size < cfg.min_face_pixels:
                break
            sample = cand if cand.size <= cfg.ransac_sample else self._rng.choice(cand, cfg.ransac_sample,
                                                                                  replace=False)
            hyp = self._rng.choice(cand, min(cfg.ransac_hypotheses, cand.size), replace=False)
            hn, hp = N[hyp], P[hyp]
            dist = np.abs(P[sample] @ hn.T - np.einsum("hi,hi->h", hp, hn))        # [s, h]
            agree = N[sample] @ hn.T > cos_n                                       # [s, h]
            counts = ((dist < tol[sample, None]) & agree).sum(0)
            best = int(np.argmax(counts))
            if counts[best] * cand.size / sample.size < cfg.min_face_pixels:
                break
            n, p0 = hn[best], hp[best]
            inl = free & (np.abs(_dot(n, PT) - p0 @ n) < tol) & (_dot(n, NT) > cos_n)
            free &= ~inl
            for _refit in range(2):  # least-squares refit on the inliers
                if inl.sum() < 3:
                    break
                q = P[inl]
                c = q.mean(0)
                n_new = np.linalg.eigh((q - c).T @ (q - c))[1][:, 0]  # smallest-variance direction
                n = n_new if n_new @ n > 0 else -n_new
                p0 = c
                inl = (free | inl) & (np.abs(_dot(n, PT) - p0 @ n) < tol) & (_dot(n, NT) > cos_n)
            if n @ (cam - p0) < 0:
                n = -n
            free &= ~inl
            labels, k = ndimage.label(inl.reshape(H, W), structure=struct)
            if k == 0:
                continue
            sizes = np.bincount(labels.ravel(), minlength=k + 1)
            # a face may grow over pixels spent as RANSAC inliers of another plane (a band where two
            # nearly coplanar faces cross) as long as no face claimed them
            avail = nvalid & ~claimed
            for lab in np.flatnonzero(sizes >= cfg.min_face_pixels):
                if lab == 0:
                    continue
                seg = (labels == lab).ravel() & avail
                if seg.sum() < cfg.min_face_pixels:
                    continue
                # the segment's own plane (nearly coplanar faces of neighbouring boxes share a RANSAC plane),
                # then region-grow on it: the connected pixels on that plane with an agreeing normal ...
                q = P[seg]
                c = q.mean(0)
                n_c = np.linalg.eigh((q - c).T @ (q - c))[1][:, 0]
                n_c = n_c if n_c @ (cam - c) > 0 else -n_c
                d_c = np.abs(_dot(n_c, PT) - c @ n_c)
                region = avail & (d_c < tol) & (_dot(n_c, NT) > cos_n)
                rl, nl = ndimage.label(region.reshape(H, W), structure=struct)
                rl = rl.ravel()
                lut = np.zeros(nl + 1, bool)
                lut[rl[seg & region]] = True
                lut[0] = False
                region = lut[rl] | seg
                # ... plus the edge pixels (no normal within the smoothing window) next to it on the plane
                rows, cols = np.divmod(np.flatnonzero(region), W)
                r0, r1 = max(rows.min() - grow_px, 0), min(rows.max() + grow_px + 1, H)
                c0, c1 = max(cols.min() - grow_px, 0), min(cols.max() + grow_px + 1, W)
                win = np.zeros((H, W), bool)
                win[r0:r1, c0:c1] = ndimage.binary_dilation(region.reshape(H, W)[r0:r1, c0:c1], struct,
                                                            iterations=grow_px)
                grown = win.ravel() & (d_c < 0.5 * tol) & (~nvalid | (_dot(n_c, NT) > cos_n)) & ~claimed
                idx = np.flatnonzero(grown | region)
                claimed[idx] = True
                free[idx] = False
                avail[idx] = False
                face = self._rectangle(idx, P, n_c, pix_area, cam)
                if face is not None:
                    # cut by the image border (more than a corner touching it): its rectangle is not the face's
                    rows, cols = np.divmod(face.idx, W)
                    face.truncated = max(np.sum(rows <= 1), np.sum(rows >= H - 2), np.sum(cols <= 1),
                                         np.sum(cols >= W - 2)) >= 6
                    faces.append(face)
        return faces

    def _rectangle(self, idx, P, n, pix_area, cam) -> _Face | None:
        q = P[idx]
        c = q.mean(0)
        rays = q - cam
        cos_inc = np.abs(rays @ n) / np.linalg.norm(rays, axis=1)
        areas = pix_area[idx] / np.maximum(cos_inc, 0.2)
        s_box = sorted(self._c.box_size)
        if areas.sum() > 1.2 * (self._c.max_tiles * s_box[2]) ** 2:  # larger than any tiling: a support
            return _Face(idx=idx, normal=n, centre=c, axes=np.zeros((2, 3)), lengths=np.full(2, np.inf),
                         area=float(areas.sum()), support=bool(abs(n @ _UP) > 0.9))
        vertical_face = abs(n @ _UP) < math.sin(math.radians(25))
        if vertical_face:
            e2 = _UP - (_UP @ n) * n
            e2 /= np.linalg.norm(e2)
            e1 = np.cross(e2, n)
            cands = [(e1, e2)]
        else:
            a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            a /= np.linalg.norm(a)
            b = np.cross(n, a)
            xy = np.stack([(q - c) @ a, (q - c) @ b], 1)
            try:
                hull = xy[ConvexHull(xy).vertices]
            except (QhullError, ValueError):
                return None
            edges = np.roll(hull, -1, 0) - hull
            angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
            cands = [(math.cos(t) * a + math.sin(t) * b, -math.sin(t) * a + math.cos(t) * b) for t in angles]
        if len(cands) > 1:  # rotating calipers on the hull: the smallest-area bounding rectangle
            hull3 = c + hull[:, :1] * a + hull[:, 1:] * b
            areas_r = [np.ptp((hull3 - c) @ e1) * np.ptp((hull3 - c) @ e2) for e1, e2 in cands]
            cands = [cands[int(np.argmin(areas_r))]]
        e1, e2 = cands[0]
        # pixel pitch along each edge: the outermost pixel centres sit half a pixel inside the true edges
        st = self._step[idx]                                      # [n, 2, 3]
        st = st[np.linalg.norm(st, axis=2).max(1) < 0.1]          # steps within the face
        pitch = np.median(np.abs(st @ np.stack([e1, e2]).T).max(1), axis=0) if len(st) else np.full(2, 0.005)
        xy = np.stack([(q - c) @ e1, (q - c) @ e2], 1)
        keep = _trim_strips(xy, np.maximum(1.5 * pitch, 0.005))
        if keep.sum() < self._c.min_face_pixels:
            return None
        idx, xy, areas = idx[keep], xy[keep], areas[keep]
        (s0, t0), (s1, t1) = np.quantile(xy, [_EDGE_Q, 1 - _EDGE_Q], axis=0)
        ext = np.array([s1 - s0, t1 - t0])
        mid = c + 0.5 * (s0 + s1) * e1 + 0.5 * (t0 + t1) * e2
        lengths = ext + pitch
        return _Face(idx=idx, normal=n, centre=mid, axes=np.stack([e1, e2]), lengths=lengths, area=float(areas.sum()))

    def _proposals(self, f: _Face, P: np.ndarray) -> list[dict]:
        """Box proposals (centre, R, pixel indices) from one face; none if it matches no box-face tiling."""
        cfg = self._c
        s = np.asarray(cfg.box_size)
        fill = f.area / max(f.lengths.prod(), 1e-9)
        if f.truncated:
            f.support = f.support or bool(abs(f.normal @ _UP) > 0.9)
            return []
        if f.support or fill < cfg.min_fill:
            f.support = bool(abs(f.normal @ _UP) > 0.9)
            return []
        upright = abs(f.normal @ _UP) > math.cos(math.radians(25)) or abs(f.normal @ _UP) < math.sin(math.radians(25))
        max_k = cfg.max_tiles if upright else 1
        best = None
        for j_n in range(3):                       # box axis along the face normal
            j1, j2 = [j for j in range(3) if j != j_n]
            for a1, a2 in ((j1, j2), (j2, j1)):    # box axes along the rectangle's e1, e2
                k1 = int(round(f.lengths[0] / s[a1]))
                k2 = int(round(f.lengths[1] / s[a2]))
                if not (1 <= k1 <= max_k and 1 <= k2 <= max_k):
                    continue
                err = max(abs(f.lengths[0] - k1 * s[a1]), abs(f.lengths[1] - k2 * s[a2]))
                key = (err > cfg.size_tol, k1 * k2, err)
                if err <= cfg.size_tol and (best is None or key < best[0]):
                    best = (key, j_n, a1, a2, k1, k2)
        if best is None:
            f.support = bool(abs(f.normal @ _UP) > 0.9)
            return []
        _, j_n, a1, a2, k1, k2 = best
        R = np.zeros((3, 3))
        R[:, j_n] = f.normal
        R[:, a1] = f.axes[0]
        R[:, a2] = f.axes[1]
        if np.linalg.det(R) < 0:
            R[:, a2] *= -1
        q = P[f.idx] - f.centre
        s1, s2 = q @ f.axes[0], q @ f.axes[1]
        out = []
        for i1 in range(k1):
            for i2 in range(k2):
                o1 = (i1 - (k1 - 1) / 2) * s[a1]
                o2 = (i2 - (k2 - 1) / 2) * s[a2]
                sel = (np.abs(s1 - o1) <= s[a1] / 2) & (np.abs(s2 - o2) <= s[a2] / 2)
                if sel.sum() < cfg.min_face_pixels / (k1 * k2):
                    continue
                tile_c = f.centre + o1 * f.axes[0] + o2 * f.axes[1]
                out.append({"centre": tile_c - f.normal * s[j_n] / 2, "R": R.copy(), "idx": f.idx[sel],
                            "weight": float(sel.sum())})
        return out

    def _refine(self, group: list[dict], P: np.ndarray, cam: np.ndarray, K: np.ndarray, T_wc: np.ndarray):
        """Point-to-plane ICP of the group's points against the box model, from each face's proposal; the
        start that ends with the most inliers (then the smallest residual) wins."""
        cfg = self._c
        h = np.asarray(cfg.box_size) / 2
        idx = np.unique(np.concatenate([g["idx"] for g in group]))
        p = P[idx]
        if p.shape[0] < cfg.min_face_pixels:
            return None
        huber = cfg.plane_tol + cfg.plane_tol_z2 * np.sum((p - cam) ** 2, 1)  # per point, grows with range
        w = np.array([g["weight"] for g in group])
        t_mean = (np.stack([g["centre"] for g in group]) * w[:, None]).sum(0) / w.sum()
        best = None
        for g in sorted(group, key=lambda g: -g["weight"])[:3]:
            res = _icp(p, g["R"].copy(), t_mean if len(group) > 1 else g["centre"].copy(), h, huber, cfg.icp_iters)
            if res is None:
                continue
            R, t = res
            r = np.abs(_box_residuals(p, R, t, h)[0])
            key = (round(float(np.mean(r < 2 * huber)), 2), -float(np.mean(np.minimum(r, 0.05))))
            if best is None or key > best[0]:
                best = (key, R, t)
        if best is None:
            return None
        (inlier, _), R, t = best
        Tb = np.eye(4)
        Tb[:3, :3], Tb[:3, 3] = R, t
        vis = _visibility(Tb, np.asarray(cfg.box_size), K, T_wc, self._depth, cfg.plane_tol, cfg.plane_tol_z2)
        Tc, size = canonical_box_pose(Tb, cfg.box_size, view_from=cam)
        return BoxFit(T_world_box=Tc, size=size, score=inlier * vis, inlier_fraction=inlier, visibility=float(vis),
                      num_points=int(p.shape[0]), num_faces=len(group))


def _icp(p: np.ndarray, R: np.ndarray, t: np.ndarray, h: np.ndarray, huber: np.ndarray, iters: int):
    """Gauss-Newton on (t, rotation) of the point-to-box-surface residuals, Huber-weighted; None if it loses
    the points (fewer than 6 within 5 cm)."""
    for _ in range(iters):
        r, nw, sw = _box_residuals(p, R, t, h)
        keep = np.abs(r) < 0.05
        if keep.sum() < 6:
            return None
        wt = np.where(np.abs(r) < huber, 1.0, huber / np.maximum(np.abs(r), 1e-9))[keep]
        J = np.concatenate([-nw[keep], np.cross(nw[keep], sw[keep] - t)], 1)  # d r / d (t, w)
        A = J.T @ (J * wt[:, None]) + 1e-6 * np.eye(6)
        dx = np.linalg.solve(A, -J.T @ (wt * r[keep]))
        t = t + dx[:3]
        R = Rotation.from_rotvec(dx[3:]).as_matrix() @ R
        if np.linalg.norm(dx) < 1e-6:
            break
    return R, t


def _dot(v: np.ndarray, AT: np.ndarray) -> np.ndarray:
    """v . a for every column a of AT [3, n] (einsum: no BLAS threads, fastest on a busy CPU)."""
    return np.einsum("i,ij->j", v, AT)


def _trim_strips(xy: np.ndarray, bins: np.ndarray, frac: float = 0.5) -> np.ndarray:
    """Mask of the points of a planar segment left after cutting thin strips off it (e.g. the band of a
    crossing plane within the inlier distance): along each axis, bins where the segment is narrower than
    ``frac`` of its typical width are dropped from the ends."""
    keep = np.ones(len(xy), bool)
    for ax in (0, 1):
        x, y = xy[keep, ax], xy[keep, 1 - ax]
        b = np.floor((x - x.min()) / bins[ax]).astype(int)
        nb = b.max() + 1
        lo = np.full(nb, np.inf)
        hi = np.full(nb, -np.inf)
        np.minimum.at(lo, b, y)
        np.maximum.at(hi, b, y)
        width = np.where(np.isfinite(lo), hi - lo, 0.0)
        if not (width > 0).any():  # a line of points: no face
            return np.zeros(len(xy), bool)
        full = width >= frac * np.percentile(width[width > 0], 75)
        first, last = np.flatnonzero(full)[[0, -1]]
        sub = np.flatnonzero(keep)
        keep[sub[(b < first) | (b > last)]] = False
    return keep


def _box_residuals(p: np.ndarray, R: np.ndarray, t: np.ndarray, h: np.ndarray):
    """Signed distance of world points to the box surface via their face (the most-outside box axis)."""
    q = (p - t) @ R
    out = np.abs(q) - h
    j = np.argmax(out, 1)
    r = out[np.arange(len(q)), j]
    nb = np.zeros_like(q)
    nb[np.arange(len(q)), j] = np.sign(q[np.arange(len(q)), j])
    sb = q - nb * r[:, None]
    return r, nb @ R.T, sb @ R.T + t


def _visibility(T: np.ndarray, size: np.ndarray, K: np.ndarray, T_wc: np.ndarray, depth: np.ndarray,
                tol0: float, tol_z2: float, min_seen: float = 0.25, n: int = 7) -> float:
    """Fraction of a box's camera-facing surface the depth image agrees with, among the parts it can judge.

    Samples an n x n grid on each camera-facing face and projects it: observed depth within 2 x the plane
    tolerance of the face = seen; observed depth farther (or no return) = the image sees through where the
    box would be (evidence against it); nearer = occluded (no evidence). Returns seen / (seen + seen-through), or 0
    when less than ``min_seen`` of the samples in the image are seen (a box hidden behind the floor, say)."""
    H, W = depth.shape
    g = (np.arange(n) + 0.5) / n - 0.5
    a, b = np.meshgrid(g, g)
    cam = T_wc[:3, 3]
    seen = through = judged = 0
    for j in range(3):
        k1, k2 = [k for k in range(3) if k != j]
        for sgn in (1.0, -1.0):
            nrm = sgn * T[:3, j]
            c = T[:3, 3] + nrm * size[j] / 2
            if nrm @ (cam - c) <= 0:
                continue
            pts = c + (a.reshape(-1, 1) * size[k1]) * T[:3, k1] + (b.reshape(-1, 1) * size[k2]) * T[:3, k2]
            pc = (pts - cam) @ T_wc[:3, :3]
            front = pc[:, 2] > 1e-3
            u = np.round(K[0, 0] * pc[:, 0] / np.where(front, pc[:, 2], 1) + K[0, 2]).astype(int)
            v = np.round(K[1, 1] * pc[:, 1] / np.where(front, pc[:, 2], 1) + K[1, 2]).astype(int)
            inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            z_obs = depth[v[inside], u[inside]]
            z_box = pc[inside, 2]
            tol = 2 * (tol0 + tol_z2 * z_box**2)
            seen += int(np.sum(np.abs(z_obs - z_box) < tol))
            through += int(np.sum((z_obs == 0) | (z_obs > z_box + tol)))
            judged += int(inside.sum())
    if seen < min_seen * judged or seen == 0:  # mostly hidden behind nearer surfaces: no evidence for it
        return 0.0
    return seen / (seen + through)


def _merge(props: list[dict], radius: float) -> list[list[dict]]:
    """Greedy grouping of proposals whose centres lie within ``radius`` of the group's first (heaviest) one."""
    props = sorted(props, key=lambda g: -g["weight"])
    groups: list[list[dict]] = []
    for g in props:
        for grp in groups:
            if np.linalg.norm(grp[0]["centre"] - g["centre"]) < radius:
                grp.append(g)
                break
        else:
            groups.append([g])
    return groups


def _suppress(fits: list[BoxFit], radius: float) -> list[BoxFit]:
    """Keep the best-scoring fit among fits whose centres converged within ``radius``."""
    out: list[BoxFit] = []
    for f in sorted(fits, key=lambda f: -f.score):
        if all(np.linalg.norm(f.T_world_box[:3, 3] - o.T_world_box[:3, 3]) >= radius for o in out):
            out.append(f)
    return out
