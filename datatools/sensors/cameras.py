"""Pinhole RGB cameras rendered from a SceneState (no GPU, no game engine).

Geometry: intrinsics K from schemas.CameraConfig (OpenCV convention: pixel centres at integer coordinates);
extrinsics = camera-to-ego 4x4 with camera axes x right, y down, z forward. The mount yaw turns the camera
about ego z (counter-clockwise, 90 = looking left); pitch_deg > 0 tilts it down (ISO 8855: right-handed
rotation about ego y, which points left).

What is drawn, for an ideal pinhole image first:
* sky above the horizon, the ground plane below it. The ego never pitches or rolls in highway-env, so the
  horizon, the ground rays and the ground depth of every pixel are fixed per camera and precomputed;
* road and lane markings: the map's whole-world label raster (datatools.bev.static_map, shared with the
  BEV) seen through the ground-plane homography, one warpPerspective with nearest sampling;
* actors as shaded 3D boxes: back faces culled, faces clipped at the near plane and filled far to near.
Then, when the config has non-zero Brown-Conrady coefficients, the ideal image is resampled into the
distorted one with cv2.remap (maps from cv2.undistortPoints); `undistort` inverts it with OpenCV.
Colours come from one label image through a palette, so depth and semantic masks match the RGB exactly.
"""
from __future__ import annotations

import math
from statistics import NormalDist
from dataclasses import dataclass, replace

import cv2
import numpy as np

from schemas import CameraConfig, FrameSchemaConfig, PAPER_DISTORTION
from schemas import default_cameras as schema_default_cameras
from schemas.errors import DrivekitError
from datatools.sim.state import SceneState
from datatools.bev.static_map import BROKEN_BIT, ROAD_BIT, SOLID_BIT, static_map_for

SKY_DEPTH_M = 1000.0
# OpenCV's default 5 iterations leave pixels of a strong lens off by ~0.5 px at the corners
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
NEAR_M = 0.05
MAX_ACTOR_RANGE_M = 120.0
# a camera needs its ground texture far less finely than the BEV; this is the resolution asked of the map raster
GROUND_PX_PER_M = 5.0

# label image values: static classes below FIRST_FACE, then one label per drawn actor face
SKY, GRASS, ROAD, MARKING = 0, 1, 2, 3
FIRST_FACE = 8
SEMANTIC_OF_STATIC = np.array([0, 1, 2, 3], np.uint8)  # sky, ground, road, lane marking; faces -> 4 vehicle
SEMANTIC_VEHICLE = 4
STATIC_COLOURS = np.array([[150, 190, 235], [88, 118, 72], [92, 92, 96], [236, 236, 228]], np.uint8)  # RGB
ACTOR_COLOURS = np.array([[180, 30, 30], [30, 60, 160], [225, 225, 225], [35, 35, 35], [160, 160, 165],
                          [220, 180, 40], [40, 120, 60], [120, 70, 40]], np.float32)
LIGHT_DIR = np.array([0.35, 0.45, 0.82]) / np.linalg.norm([0.35, 0.45, 0.82])  # ego frame, from above-front-left

_GROUND_LUT = np.full(256, GRASS, np.uint8)
for _bits in range(256):
    if _bits & (SOLID_BIT | BROKEN_BIT):
        _GROUND_LUT[_bits] = MARKING
    elif _bits & ROAD_BIT:
        _GROUND_LUT[_bits] = ROAD

# box faces as corner indices (corners: 0-3 bottom, 4-7 top, each front-left, front-right, rear-right,
# rear-left): top, front, right, rear, left; the bottom face is never seen from above the ground
_BOX_FACES = np.array([[4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
_BOX_SIGNS = np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
                      np.float64)


def default_cameras(width: int = 160, height: int = 96, fov_deg: float = 100.0,
                    distortion: bool = False) -> tuple[CameraConfig, ...]:
    """The paper's four cameras (front, left, right, back) at a CPU-friendly resolution.

    distortion=True gives every camera the paper's Brown-Conrady coefficients (schemas.PAPER_DISTORTION).
    """
    d = tuple(PAPER_DISTORTION) if distortion else (0.0,) * 5
    return tuple(replace(c, width=width, height=height, fov_deg=fov_deg, distortion=d) for c in schema_default_cameras())


def camera_to_ego(cfg: CameraConfig) -> np.ndarray:
    """4x4 camera-to-ego transform (camera x right, y down, z forward)."""
    yaw, pitch = math.radians(cfg.yaw_deg), math.radians(cfg.pitch_deg)
    # columns: the camera's x, y, z axes in the ego frame for a camera looking along ego +x
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3] = rz @ ry @ base
    t[:3, 3] = (cfg.x, cfg.y, cfg.z)
    return t


def undistort(image: np.ndarray, intrinsics: np.ndarray, distortion) -> np.ndarray:
    """Undo Brown-Conrady distortion (OpenCV's model, k1 k2 p1 p2 k3), keeping the same intrinsics."""
    return cv2.undistort(image, np.asarray(intrinsics, np.float64), np.asarray(distortion, np.float64))


def undistort_points(pixels: np.ndarray, intrinsics: np.ndarray, distortion) -> np.ndarray:
    """(N, 1, 2) distorted pixels -> ideal pixels (same K), iterated to convergence."""
    k, d = np.asarray(intrinsics, np.float64), np.asarray(distortion, np.float64)
    legacy = getattr(cv2, "undistortPointsIter", None)  # OpenCV 4 spells the iterating variant this way
    if legacy is not None:
        return legacy(pixels, k, d, None, k, UNDISTORT_CRITERIA)
    return cv2.undistortPoints(pixels, k, d, R=None, P=k, criteria=UNDISTORT_CRITERIA)


class Camera:
    """One calibrated camera and everything about it that does not change from frame to frame."""

    def __init__(self, cfg: CameraConfig):
        if cfg.width < 8 or cfg.height < 8 or not 1.0 < cfg.fov_deg < 179.0:
            raise DrivekitError(f"camera {cfg.name!r}: need width, height >= 8 and 1 < fov_deg < 179, "
                                f"got {cfg.width}x{cfg.height}, fov {cfg.fov_deg}")
        self.cfg = cfg
        self.name = cfg.name
        self.K = cfg.intrinsics().astype(np.float64)
        self.D = np.asarray(cfg.distortion, np.float64)
        self.extrinsics = camera_to_ego(cfg)
        self.ego_to_cam = np.linalg.inv(self.extrinsics)
        h, w = cfg.height, cfg.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        # per-pixel ray with z_cam = 1, so a distance t along it is the z-depth
        self.rays_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)], -1)
        dz = self.rays_cam @ self.extrinsics[:3, :3][2]
        self.ground = dz < -1e-6
        self.sky_index = np.flatnonzero(~self.ground.ravel())
        with np.errstate(divide="ignore"):
            depth = np.where(self.ground, -cfg.z / np.where(self.ground, dz, -1.0), SKY_DEPTH_M)
        self.ground_depth = np.minimum(depth, SKY_DEPTH_M).astype(np.float32)
        self.static_labels = np.where(self.ground, GRASS, SKY).astype(np.uint8)
        self.distorted = bool(np.any(self.D != 0))
        if self.distorted:
            # for every pixel of the distorted image, where it lies in the ideal pinhole image
            grid = np.stack([u, v], -1).reshape(-1, 1, 2)
            ideal = undistort_points(grid, self.K, self.D).reshape(h, w, 2).astype(np.float32)
            self.map_x, self.map_y = ideal[..., 0].copy(), ideal[..., 1].copy()

    # ------------------------------------------------------------------ geometry
    def project(self, pts_ego: np.ndarray) -> np.ndarray:
        """(N, 3) ego-frame points -> (N, 2) pixels of this camera (with its distortion), via cv2.projectPoints.

        Points behind the camera are projected too; check ego_to_cam z > 0 first where that matters.
        """
        rvec, _ = cv2.Rodrigues(self.ego_to_cam[:3, :3])
        uv, _ = cv2.projectPoints(np.asarray(pts_ego, np.float64).reshape(-1, 1, 3), rvec, self.ego_to_cam[:3, 3],
                                  self.K, self.D)
        return uv.reshape(-1, 2)

    def distort(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Ideal pinhole image -> the image this camera's lens makes (identity without distortion)."""
        if not self.distorted:
            return image
        return cv2.remap(image, self.map_x, self.map_y, interpolation, borderMode=cv2.BORDER_REPLICATE)

    def ground_homography(self, ego_pose, raster_affine: np.ndarray) -> np.ndarray:
        """3x3 map from label-raster pixels (OpenCV centres) to ideal image pixels, for the ground plane z = 0."""
        ex, ey, eyaw = (float(v) for v in ego_pose)
        c, s = math.cos(eyaw), math.sin(eyaw)
        world_from_raster = np.vstack([cv2.invertAffineTransform(raster_affine), [0, 0, 1]])
        world_from_raster = world_from_raster @ np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
        ego_from_world = np.array([[c, s, -c * ex - s * ey], [-s, c, s * ex - c * ey], [0, 0, 1]])
        r, t = self.ego_to_cam[:3, :3], self.ego_to_cam[:3, 3]
        cam_from_ground = np.column_stack([r[:, 0], r[:, 1], t])
        return self.K @ cam_from_ground @ ego_from_world @ world_from_raster


@dataclass
class _Face:
    polygon: np.ndarray  # (M, 2) ideal pixels
    distance: float
    colour: np.ndarray  # (3,) RGB float
    normal_cam: np.ndarray  # plane n . X = d in the camera frame
    offset: float


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a 3D polygon (camera frame) to z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            out.append(a + (b - a) * ((near - a[2]) / (b[2] - a[2])))
    return np.array(out)


def box_corners_3d(actors) -> np.ndarray:
    """(N, 8, 3) corners of actor boxes standing on the ground, in the actors' frame."""
    c, s = np.cos(actors.yaw), np.sin(actors.yaw)
    lx = _BOX_SIGNS[None, :, 0] * (actors.length[:, None] / 2)
    ly = _BOX_SIGNS[None, :, 1] * (actors.width[:, None] / 2)
    z = _BOX_SIGNS[None, :, 2] * actors.height[:, None]
    return np.stack([actors.x[:, None] + c[:, None] * lx - s[:, None] * ly,
                     actors.y[:, None] + s[:, None] * lx + c[:, None] * ly, z], -1)


def _face_normals(actors) -> np.ndarray:
    """(N, 5, 3) outward ego-frame normals in _BOX_FACES order: top, front, right, rear, left."""
    c, s = np.cos(actors.yaw), np.sin(actors.yaw)
    z = np.zeros_like(c)
    fwd = np.stack([c, s, z], -1)
    left = np.stack([-s, c, z], -1)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), fwd.shape)
    return np.stack([up, fwd, -left, -fwd, left], 1)


class CameraRig:
    """All cameras of a FrameSchemaConfig; `render(scene)` gives exactly the schema's camera.* fields."""

    def __init__(self, cameras: tuple[CameraConfig, ...] | None = None, depth: bool = False, semantic: bool = False,
                 noise_std: float = 2.0, seed: int = 0):
        cameras = cameras if cameras is not None else default_cameras()
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise DrivekitError(f"camera names must be unique, got {names}")
        if noise_std < 0:
            raise DrivekitError(f"camera noise_std must be >= 0, got {noise_std}")
        self.cameras = [Camera(c) for c in cameras]
        self.depth, self.semantic = depth, semantic
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng(seed)
        # zero-mean Gaussian by inverse-CDF lookup: 256 quantiles make one uint8 draw a noise sample
        quantiles = [NormalDist(0.0, max(noise_std, 1e-9)).inv_cdf((k + 0.5) / 256) for k in range(256)]
        self._noise_table = np.round(quantiles).astype(np.int16)

    @staticmethod
    def from_schema_config(cfg: FrameSchemaConfig, noise_std: float = 2.0, seed: int = 0) -> "CameraRig":
        return CameraRig(cfg.cameras, depth=cfg.camera_depth, semantic=cfg.camera_semantic, noise_std=noise_std,
                         seed=seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ per frame
    def _ground_labels(self, cam: Camera, scene: SceneState) -> np.ndarray:
        labels = cam.static_labels.copy()
        if scene.map is None or not scene.map.lanes:
            return labels
        sm = static_map_for(scene.map)
        raster, affine = sm.label_raster(sm.raster_ppm(GROUND_PX_PER_M))
        hmg = cam.ground_homography(scene.ego.pose, affine)
        bits = cv2.warpPerspective(raster, hmg, (cam.cfg.width, cam.cfg.height), flags=cv2.INTER_NEAREST,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        labels = cv2.LUT(bits, _GROUND_LUT)
        labels.ravel()[cam.sky_index] = SKY
        return labels

    def _faces(self, cam: Camera, scene: SceneState) -> list[_Face]:
        a = scene.actors
        if not len(a):
            return []
        r, t = cam.ego_to_cam[:3, :3], cam.ego_to_cam[:3, 3]
        corners = box_corners_3d(a)  # ego frame
        cc = corners @ r.T + t  # camera frame
        zs = cc[..., 2]
        in_front = zs > NEAR_M
        # some corner in front, inside the horizontal fov or with corners either side of the optical axis
        tan_half = cam.cfg.width / 2 / cam.K[0, 0] * 1.05
        inside = in_front & (np.abs(cc[..., 0]) <= tan_half * np.maximum(zs, NEAR_M))
        straddle = in_front.any(1) & (cc[..., 0] > 0).any(1) & (cc[..., 0] < 0).any(1)
        close = np.linalg.norm(cc.mean(1), axis=1) < MAX_ACTOR_RANGE_M
        keep = np.flatnonzero((inside.any(1) | straddle) & close)
        if not len(keep):
            return []
        normals = _face_normals(a)[keep]  # (n, 5, 3) ego
        face_ego = corners[keep][:, _BOX_FACES]  # (n, 5, 4, 3)
        face_cam = cc[keep][:, _BOX_FACES]
        to_cam = cam.extrinsics[:3, 3] - face_ego.mean(2)
        front = np.einsum("nfk,nfk->nf", normals, to_cam) > 0  # back faces culled
        dist = np.linalg.norm(face_cam.mean(2), axis=-1)
        shade = 0.45 + 0.55 * np.maximum(0.0, normals @ LIGHT_DIR)
        colours = ACTOR_COLOURS[a.ids[keep] % len(ACTOR_COLOURS)][:, None] * shade[..., None]
        normals_cam = normals @ r.T
        offsets = np.einsum("nfk,nfk->nf", normals_cam, face_cam[:, :, 0])
        fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
        out = []
        for n, f in zip(*np.nonzero(front)):
            poly = face_cam[n, f]
            if (poly[:, 2] < NEAR_M).any():
                poly = _clip_near(poly, NEAR_M)
                if len(poly) < 3:
                    continue
            px = np.stack([poly[:, 0] / poly[:, 2] * fx + cx, poly[:, 1] / poly[:, 2] * fy + cy], -1)
            out.append(_Face(px, float(dist[n, f]), colours[n, f], normals_cam[n, f], float(offsets[n, f])))
        out.sort(key=lambda fc: -fc.distance)
        # labels are uint8: the farthest faces beyond its range are the smallest and are dropped
        return out[-(256 - FIRST_FACE):]

    def render_one(self, cam: Camera, scene: SceneState) -> dict[str, np.ndarray]:
        labels = self._ground_labels(cam, scene)
        faces = self._faces(cam, scene)
        for k, fc in enumerate(faces):
            pts = np.round(fc.polygon * 16).astype(np.int32)
            cv2.fillConvexPoly(labels, pts, FIRST_FACE + k, lineType=cv2.LINE_8, shift=4)
        if cam.distorted:
            labels = cam.distort(labels, cv2.INTER_NEAREST)
        palette = np.zeros((256, 3), np.uint8)
        palette[:len(STATIC_COLOURS)] = STATIC_COLOURS
        if faces:
            palette[FIRST_FACE:FIRST_FACE + len(faces)] = np.array([fc.colour for fc in faces])
        image = np.take(palette, labels, axis=0)
        if self.noise_std > 0:
            draws = np.frombuffer(self.rng.bytes(image.size), np.uint8).reshape(image.shape)
            image = np.clip(image + np.take(self._noise_table, draws), 0, 255).astype(np.uint8)
        p = f"camera.{cam.name}"
        out = {f"{p}.image": image, f"{p}.intrinsics": cam.K.astype(np.float32),
               f"{p}.extrinsics": cam.extrinsics.astype(np.float32), f"{p}.distortion": cam.D.astype(np.float32)}
        if self.depth:
            out[f"{p}.depth"] = self._depth(cam, labels, faces).astype(np.float16)
        if self.semantic:
            sem = np.full(256, SEMANTIC_VEHICLE, np.uint8)
            sem[:FIRST_FACE] = 0
            sem[:len(SEMANTIC_OF_STATIC)] = SEMANTIC_OF_STATIC
            out[f"{p}.semantic"] = cv2.LUT(labels, sem)
        return out

    def _depth(self, cam: Camera, labels: np.ndarray, faces: list[_Face]) -> np.ndarray:
        depth = cam.distort(cam.ground_depth, cv2.INTER_NEAREST).copy()
        on_face = labels >= FIRST_FACE
        if faces and on_face.any():
            rays = cam.rays_cam
            if cam.distorted:
                rays = np.stack([cam.distort(rays[..., k].astype(np.float32), cv2.INTER_LINEAR) for k in range(3)], -1)
            k = labels[on_face].astype(np.intp) - FIRST_FACE
            normals = np.array([fc.normal_cam for fc in faces])[k]
            offsets = np.array([fc.offset for fc in faces])[k]
            denom = np.einsum("ij,ij->i", normals, rays[on_face])
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(np.abs(denom) > 1e-9, offsets / denom, SKY_DEPTH_M)
            depth[on_face] = np.clip(t, NEAR_M, SKY_DEPTH_M)
        return depth

    def render(self, scene: SceneState) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for cam in self.cameras:
            out.update(self.render_one(cam, scene))
        return out


def render_cameras(scene: SceneState, rig: CameraRig | None = None) -> dict[str, np.ndarray]:
    """camera.<name>.{image, intrinsics, extrinsics, distortion[, depth, semantic]} for every camera of rig."""
    return (rig or CameraRig()).render(scene)
