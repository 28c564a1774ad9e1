"""docs/simulator_shapes.png: one sweep of the nuScenes-like sensor (32 beams, 1,084 firings,
calibrated intensity, level mount) on a car, a truck, a walking pedestrian and a cyclist,
each alone at the given range; points in the object's frame, coloured by intensity.

    python -m benchmarks.shapes_figure docs/simulator_shapes.png
"""
import sys
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from ehope.sim.lidar import BoxSet, LidarConfig, RayCaster
from ehope.sim.shapes import CATEGORY_SPECS, DT, agent_parts
from ehope.sim.world import build_path, static_track, track_on_path

LIDAR = LidarConfig(azimuth_steps=1084, max_range=100.0, intensity_model="calibrated")


def render(track, frame, xy, yaw, seed=0):
    parts = agent_parts(track, frame + 1)
    c, s = np.cos(yaw), np.sin(yaw)
    off = parts.at(frame)
    center = np.stack([xy[0] + off[:, 0] * c - off[:, 1] * s, xy[1] + off[:, 0] * s + off[:, 1] * c,
                       off[:, 2] - LIDAR.mount_height], -1)
    n = len(center)
    sweep = RayCaster(LIDAR).cast(BoxSet(center=center, size=parts.size, yaw=np.full(n, yaw),
                                         reflectivity=parts.reflectivity, group=np.zeros(n, np.int64)),
                                  np.random.default_rng(seed))
    p = sweep.points[sweep.hit_box >= 0]
    dx, dy = p[:, 0] - xy[0], p[:, 1] - xy[1]  # into the object's frame
    return np.stack([dx * c + dy * s, -dx * s + dy * c, p[:, 2] + LIDAR.mount_height], -1), p[:, 3], track.size


rng = np.random.default_rng(0)
car = static_track("vehicle.car", (0, 0), 0.0, 1, rng, size=CATEGORY_SPECS["vehicle.car"][0])
truck = static_track("vehicle.truck", (0, 0), 0.0, 1, rng, size=CATEGORY_SPECS["vehicle.truck"][0])
path = build_path((0.0, 0.0), 0.0, [("straight", 100.0)])
walker = track_on_path("human.pedestrian.adult", path, 10 + np.arange(40) * 1.4 * DT, rng,
                       size=CATEGORY_SPECS["human.pedestrian.adult"][0])
parts = agent_parts(walker, 40)
legs = parts.center[:, 0, 0]
stride_frame = int(np.argmax(legs))  # legs apart
cyclist = static_track("vehicle.bicycle", (0, 0), 0.0, 1, rng, size=CATEGORY_SPECS["vehicle.bicycle"][0])
objects = [("car, 9 m (back and left side)", render(car, 0, (7.0, -6.0), 0.35)),
           ("truck, 12 m (front and left side)", render(truck, 0, (9.0, -8.0), 1.62)),
           ("pedestrian walking, 6 m (left side)", render(walker, stride_frame, (5.0, -3.3), 0.99)),
           ("cyclist, 6 m (left side)", render(cyclist, 0, (4.5, -4.0), 0.845))]
fig, axes = plt.subplots(2, 4, figsize=(15, 6.2), gridspec_kw={"height_ratios": [1, 1]})
for k, (title, (pts, inten, size)) in enumerate(objects):
    w, l, h = size
    for row, (i, j, lab) in enumerate(((0, 2, "z"), (0, 1, "y"))):
        ax = axes[row, k]
        sc = ax.scatter(pts[:, i], pts[:, j], c=inten, s=5, cmap="viridis", vmin=0, vmax=255)
        if row == 0:
            ax.add_patch(plt.Rectangle((-l / 2, 0), l, h, fill=False, ls="--", lw=0.8, color="grey"))
            ax.set_title(f"{title}\nside view ({len(pts)} points)", fontsize=9)
        else:
            ax.add_patch(plt.Rectangle((-l / 2, -w / 2), l, w, fill=False, ls="--", lw=0.8, color="grey"))
            ax.set_title("bird's-eye view", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x along heading (m)", fontsize=8)
        ax.set_ylabel(f"{lab} (m)", fontsize=8)
        ax.tick_params(labelsize=7)
fig.colorbar(sc, ax=axes, shrink=0.6, label="intensity (calibrated; > 100 retro-reflective)")
fig.savefig(sys.argv[1] if len(sys.argv) > 1 else "docs/simulator_shapes.png", dpi=110, bbox_inches="tight")
