"""Re-encodes a LeRobot image dataset (for example `avavla sim demos`) as a video dataset
with the real `lerobot` (its default AV1 encoding: libsvtav1, g=2, crf 30), for the
streaming benchmark of README "Streaming video datasets".

  python benches/video_dataset.py SRC_DIR DST_DIR
(a venv with `pip install "lerobot[dataset]==0.6.1"`, Python >= 3.12)
"""

import sys
from pathlib import Path

import numpy as np

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main(src, dst):
    source = LeRobotDataset("avavla/source", root=src)
    features = {
        k: dict(v, dtype="video") if v["dtype"] == "image" else v
        for k, v in source.meta.features.items()
        if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    out = LeRobotDataset.create("avavla/video", fps=source.fps, features=features, root=dst, use_videos=True)
    cameras = [k for k, v in features.items() if v["dtype"] == "video"]
    episode = None
    for i in range(len(source)):
        item = source[i]
        if episode is not None and int(item["episode_index"]) != episode:
            out.save_episode()
        episode = int(item["episode_index"])
        frame = {k: item[k].numpy() for k in features if k not in cameras}
        for k in cameras:  # float CHW in [0, 1] -> u8 HWC
            frame[k] = (item[k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        frame["task"] = item["task"]
        out.add_frame(frame)
    out.save_episode()
    out.finalize()
    print(f"wrote {out.meta.total_episodes} episodes, {out.meta.total_frames} frames to {dst}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
