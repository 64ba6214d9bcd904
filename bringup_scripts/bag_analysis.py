"""A recorded run from its bag alone: the paper's metrics, before/after renders and an MP4.

The scene comes from the bag's /scene, the arm from /joint_states and every object (the held
one too) from /ground_truth/objects, the models' view from /estimator/objects and the task from
/mpc/status, all by their header stamps (sim time). For pictures, a MuJoCo copy of the scene is
posed at each instant and rendered offscreen (EGL). No ROS is needed.

    bag_analysis.py BAG [--out DIR] [--fps 20] [--width 640] [--height 480] [--no-video]
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

TOPICS = ("/scene", "/joint_states", "/ground_truth/objects", "/estimator/objects",
          "/mpc/status")


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


@dataclass
class RunTimeline:
    scene: object                  # the first SceneDescription (rosbags message)
    joint_times: list[float]
    joints: list[np.ndarray]       # arm positions, panda joint order
    truth_times: list[float]
    truth: list[dict]              # name -> (pos, quat)
    statuses: list                 # TaskStatus messages in bag order
    estimates: list                # (t, poses, predicted names) from /estimator/objects

    @property
    def start(self) -> float:
        return min(self.joint_times[0], self.truth_times[0])

    @property
    def end(self) -> float:
        return max(self.joint_times[-1], self.truth_times[-1])

    def at(self, t: float) -> tuple[np.ndarray, dict]:
        """The latest arm positions and object poses at or before sim time t."""
        j = max(0, bisect.bisect_right(self.joint_times, t) - 1)
        k = max(0, bisect.bisect_right(self.truth_times, t) - 1)
        return self.joints[j], self.truth[k]


def read_timeline(bag: Path | str) -> RunTimeline:
    """The run recorded in a bag (recovered first if its recorder was killed)."""
    from recorder import make_typestore
    from replay import open_bag
    from rosbags.rosbag2 import Reader

    from packitin_core import panda
    from packitin_core.messages import poses_from_states

    typestore = make_typestore()
    scene, statuses, estimates = None, [], []
    joint_times, joints, truth_times, truth = [], [], [], []
    with Reader(open_bag(bag)) as reader:
        connections = [c for c in reader.connections if c.topic in TOPICS]
        for connection, _, raw in reader.messages(connections=connections):
            msg = typestore.deserialize_cdr(raw, connection.msgtype)
            if connection.topic == "/scene":
                scene = scene or msg
            elif connection.topic == "/joint_states":
                index = {name: i for i, name in enumerate(msg.name)}
                if all(name in index for name in panda.JOINT_NAMES):
                    joint_times.append(_stamp(msg.header))
                    joints.append(np.array([msg.position[index[n]] for n in panda.JOINT_NAMES]))
            elif connection.topic == "/ground_truth/objects":
                truth_times.append(_stamp(msg.header))
                truth.append(poses_from_states(msg))
            elif connection.topic == "/estimator/objects":
                predicted = {s.name for s in msg.objects if s.source == 1}  # SOURCE_PREDICTED
                estimates.append((_stamp(msg.header), poses_from_states(msg), predicted))
            else:
                statuses.append(msg)
    if scene is None or not joints or not truth:
        raise ValueError(f"{bag}: no /scene, /joint_states or /ground_truth/objects recorded")
    order = np.argsort(joint_times, kind="stable")
    joint_times, joints = [joint_times[i] for i in order], [joints[i] for i in order]
    order = np.argsort(truth_times, kind="stable")
    truth_times, truth = [truth_times[i] for i in order], [truth[i] for i in order]
    return RunTimeline(scene, joint_times, joints, truth_times, truth, statuses, estimates)


def run_metrics(timeline: RunTimeline) -> dict:
    """Outcome, execution time, final distance and the paper's M_pos, M_rot, M_per, over the
    part of the run in which a goal was active (running status messages)."""
    from trial_metrics import OUTCOMES, FailureMetrics

    metrics = FailureMetrics(held=timeline.scene.object_to_pack.name,
                             objects=[o.name for o in timeline.scene.objects])
    for t, poses in zip(timeline.truth_times, timeline.truth, strict=True):
        metrics.add_truth(t, poses)
    for t, poses, predicted in timeline.estimates:
        metrics.add_estimate(t, poses, predicted)
    goal = [s for s in timeline.statuses if s.stage != 0]  # STAGE_IDLE: no goal
    if not goal:
        return {"outcome": "no goal", **metrics.summary()}
    start = _stamp(goal[0].header) - goal[0].execution_time
    final = goal[-1]
    return {"outcome": OUTCOMES.get(final.outcome, "unknown"), "message": final.message,
            "stage": int(final.stage), "execution_time": float(final.execution_time),
            "final_distance": float(final.distance_to_goal),
            **metrics.summary(start, _stamp(final.header))}


class SceneRenderer:
    """A MuJoCo copy of the recorded scene, posed from the timeline and rendered offscreen."""

    def __init__(self, scene_msg, width: int, height: int):
        import mujoco

        from packitin_core.messages import scene_from_description
        from packitin_core.world import World, WorldOptions

        # The held object on a free joint (suction mode) so that its recorded pose is shown.
        self.world = World(scene_from_description(scene_msg), WorldOptions(held_mode="suction"))
        self.model, self.data = self.world.model, mujoco.MjData(self.world.model)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
        self.renderers = {}
        self.width, self.height = width, height
        m = self.model
        self.qpos_of = {name: int(m.joint(f"{name}_joint").qposadr[0])
                        for name in [*self.world.object_names, self.world.held_name]}

    def pose(self, arm: np.ndarray, objects: dict) -> None:
        import mujoco

        self.data.qpos[:] = self.world.home_qpos
        self.data.qpos[self.world.arm_qpos] = arm
        for name, (pos, quat) in objects.items():
            adr = self.qpos_of.get(name)
            if adr is not None:
                self.data.qpos[adr:adr + 3] = pos
                self.data.qpos[adr + 3:adr + 7] = quat
        mujoco.mj_forward(self.model, self.data)

    def render(self, camera: str, show_robot: bool, shadows: bool = True) -> np.ndarray:
        """camera: one of the model's, or "video" (a close look into the container).
        Shadows cost about five times the rest of a frame in software rendering."""
        import mujoco

        from packitin_core import panda

        if camera not in self.renderers:
            self.renderers[camera] = mujoco.Renderer(self.model, self.height, self.width)
        options = mujoco.MjvOption()
        options.geomgroup[panda.ROBOT_GROUP] = int(show_robot)
        renderer = self.renderers[camera]
        renderer.update_scene(self.data, camera=self._video_camera() if camera == "video"
                              else camera, scene_option=options)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = shadows
        return renderer.render().copy()

    def _video_camera(self):
        import mujoco

        camera = mujoco.MjvCamera()
        camera.lookat[:] = np.asarray(self.world.scene.container.pos) + [0.0, 0.0, 0.08]
        camera.distance, camera.azimuth, camera.elevation = 0.95, 150.0, -42.0
        return camera

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()


def render_run(bag: Path | str, out: Path | str, fps: float = 20.0, width: int = 640,
               height: int = 480, video: bool = True, progress: bool = False) -> dict:
    """Write before.png, after.png (overhead, no robot) and run.mp4 (into the container, the
    arm shown) into out."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from PIL import Image

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timeline = read_timeline(bag)
    renderer = SceneRenderer(timeline.scene, width, height)
    files = {}
    try:
        for label, t in (("before", timeline.start), ("after", timeline.end)):
            renderer.pose(*timeline.at(t))
            path = out / f"{label}.png"
            Image.fromarray(renderer.render("overhead", show_robot=False)).save(path)
            files[label] = str(path)
        if video:
            files["video"] = str(_write_video(timeline, renderer, out / "run.mp4", fps,
                                              progress))
    finally:
        renderer.close()
    return files


def _write_video(timeline: RunTimeline, renderer: SceneRenderer, path: Path, fps: float,
                 progress: bool) -> Path:
    import imageio_ffmpeg
    from tqdm import tqdm

    times = np.arange(timeline.start, timeline.end + 1e-9, 1.0 / fps)
    writer = imageio_ffmpeg.write_frames(str(path), (renderer.width, renderer.height), fps=fps,
                                         codec="libx264", pix_fmt_out="yuv420p", quality=7,
                                         macro_block_size=8, ffmpeg_log_level="error")
    writer.send(None)  # start ffmpeg
    try:
        for t in tqdm(times, desc="video", unit="frame", disable=None if progress else True,
                      leave=False):
            renderer.pose(*timeline.at(float(t)))
            writer.send(np.ascontiguousarray(renderer.render("video", True, shadows=False)))
    finally:
        writer.close()
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--out", type=Path, help="folder of the pictures (default: the bag's)")
    parser.add_argument("--fps", type=float, default=20.0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--no-video", action="store_true")
    parser.add_argument("--no-render", action="store_true", help="metrics only")
    args = parser.parse_args(argv)
    try:
        print(json.dumps(run_metrics(read_timeline(args.bag))))
        if not args.no_render:
            files = render_run(args.bag, args.out or args.bag, args.fps, args.width,
                               args.height, video=not args.no_video, progress=True)
            for label, path in files.items():
                print(f"{label}: {path}")
    except (OSError, ValueError) as error:
        print(f"bag_analysis: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
