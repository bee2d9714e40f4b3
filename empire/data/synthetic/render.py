"""The synthetic video: objects and two hand skeletons drawn from the head camera."""

from __future__ import annotations

import cv2
import numpy as np

from empire.data.egodex import SIDES
from empire.data.synthetic.scene import TABLE_Y, scaled_intrinsics
from empire.data.synthetic.tasks import SceneObject

class Renderer:
    def __init__(self, width: int, height: int, rng: np.random.Generator):
        self.width, self.height = width, height
        self.intrinsics = scaled_intrinsics(width, height)
        self.table_color = tuple(int(c) for c in rng.integers(110, 170, size=3))
        self.background = tuple(int(c) for c in rng.integers(200, 245, size=3))

    def project(self, world_to_camera: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        z = np.maximum(cam[:, 2], 1e-3)
        k = self.intrinsics
        uv = np.stack([k[0, 0] * cam[:, 0] / z + k[0, 2], k[1, 1] * cam[:, 1] / z + k[1, 2]], axis=1)
        return uv, cam[:, 2]

    def render(self, world_to_camera: np.ndarray, objects: list[SceneObject],
               hands: dict[str, dict[str, np.ndarray]], hands_visible: bool) -> np.ndarray:

        image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        image[:] = self.background
        s = 16  # sub-pixel precision for anti-aliased drawing
        table = np.array([[-0.6, TABLE_Y, -0.15], [0.6, TABLE_Y, -0.15], [0.6, TABLE_Y, -1.0], [-0.6, TABLE_Y, -1.0]])
        uv, _ = self.project(world_to_camera, table)
        cv2.fillConvexPoly(image, np.round(uv * s).astype(np.int32), self.table_color, cv2.LINE_AA, 4)
        polygons = []  # (depth, points, color)
        for obj in objects:
            polygons += self._object_polygons(world_to_camera, obj)
        for _, points, color in sorted(polygons, key=lambda p: -p[0]):
            cv2.fillConvexPoly(image, np.round(points * s).astype(np.int32), color, cv2.LINE_AA, 4)
        if hands_visible:
            for side in SIDES:
                self._draw_hand(image, world_to_camera, hands[side], side)
        return image

    def _object_polygons(self, world_to_camera: np.ndarray, obj: SceneObject) -> list:
        polygons = []
        if obj.kind == "box":
            half = np.array(obj.size) / 2
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + obj.position
            uv, depth = self.project(world_to_camera, corners)
            faces = [((0, 1, 3, 2), 0.55), ((4, 5, 7, 6), 0.75), ((0, 1, 5, 4), 0.4), ((2, 3, 7, 6), 1.0),
                     ((0, 2, 6, 4), 0.65), ((1, 3, 7, 5), 0.85)]
            camera_position = -world_to_camera[:3, :3].T @ world_to_camera[:3, 3]
            for face, shade in faces:
                centre = corners[list(face)].mean(0)
                normal = centre - obj.position
                if np.dot(normal, camera_position - centre) <= 0:
                    continue  # back face
                color = tuple(int(c * shade) for c in obj.color)
                polygons.append((float(depth[list(face)].mean()), uv[list(face)], color))
        elif obj.kind == "disc":
            angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            ring = obj.position + np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], 1) * obj.size[0]
            uv, depth = self.project(world_to_camera, ring + np.array([0, obj.size[1] / 2, 0]))
            polygons.append((float(depth.mean()) + 0.01, uv, obj.color))
        else:  # ball: a shaded disc of the projected radius
            uv, depth = self.project(world_to_camera, obj.position[None])
            radius = obj.size[0] * self.intrinsics[0, 0] / depth[0]
            angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
            circle = uv[0] + radius * np.stack([np.cos(angles), np.sin(angles)], 1)
            polygons.append((float(depth[0]), circle, obj.color))
        return polygons

    def _draw_hand(self, image: np.ndarray, world_to_camera: np.ndarray, joints: dict[str, np.ndarray], side: str) -> None:

        skin = (225, 180, 150) if side == "left" else (205, 160, 130)
        names = list(joints)
        uv, depth = self.project(world_to_camera, np.stack([joints[n][:3, 3] for n in names]))
        if (depth < 0.05).any():
            return
        point = {n: uv[i] for i, n in enumerate(names)}
        width = max(1, int(round(0.014 * self.intrinsics[0, 0] / float(np.median(depth)))))
        s = 16
        palm = np.stack([point[f"{side}Hand"], point[f"{side}IndexFingerKnuckle"], point[f"{side}LittleFingerKnuckle"]])
        cv2.fillConvexPoly(image, np.round(palm * s).astype(np.int32), skin, cv2.LINE_AA, 4)
        chains = [["Hand", "ThumbKnuckle", "ThumbIntermediateBase", "ThumbIntermediateTip", "ThumbTip"]]
        chains += [[f"{f}FingerKnuckle", f"{f}FingerIntermediateBase", f"{f}FingerIntermediateTip", f"{f}FingerTip"]
                   for f in ("Index", "Middle", "Ring", "Little")]
        for chain in chains:
            pts = np.round(np.stack([point[side + n] for n in chain]) * s).astype(np.int32)
            cv2.polylines(image, [pts], False, skin, width, cv2.LINE_AA, 4)
