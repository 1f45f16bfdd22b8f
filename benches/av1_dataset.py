"""Re-encodes the cameras of a LeRobot v3.0 PNG dataset (for example `avavla sim demos`) as
AV1 video features without installing lerobot (which needs Python >= 3.12 and torch): the
frames are encoded as lerobot's `encode_video_frames` encodes them (PyAV, libsvtav1,
yuv420p, g=2, crf=30), every episode back to back in one MP4 per camera as a v3.0 packed
file, `meta/info.json` gets the video features and `video_path`, `meta/episodes` each
episode's `videos/<camera>/{chunk_index, file_index, from_timestamp, to_timestamp}`, and the
data files lose their image columns. `avavla data check DST` reads it back whole.
`benches/video_dataset.py` does the same through the real lerobot.

  python benches/av1_dataset.py SRC_DIR DST_DIR
(a venv with `pip install av pyarrow pillow`)
"""

import io
import json
import shutil
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def main(src, dst):
    shutil.copytree(src, dst)
    info = json.loads((dst / "meta/info.json").read_text())
    cameras = [k for k, v in info["features"].items() if v["dtype"] == "image"]
    fps = info["fps"]
    data_files = sorted((dst / "data").glob("*/*.parquet"))
    tables = [pq.read_table(p) for p in data_files]
    for key in cameras:
        h, w, _ = info["features"][key]["shape"]
        path = dst / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), "w") as container:
            stream = container.add_stream("libsvtav1", rate=fps, options={"g": "2", "crf": "30"})
            stream.codec_context.pix_fmt = "yuv420p"
            stream.codec_context.height, stream.codec_context.width = h, w
            for table in tables:
                for cell in table.column(key).to_pylist():
                    img = np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
                    for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                        container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        info["features"][key] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": "av1",
                     "video.pix_fmt": "yuv420p", "video.fps": fps, "video.channels": 3,
                     "has_audio": False, "video.g": 2, "video.crf": 30},
        }
    for path, table in zip(data_files, tables):
        pq.write_table(table.drop_columns(cameras), path)
    episodes_path = sorted((dst / "meta/episodes").glob("*/*.parquet"))
    assert len(episodes_path) == 1, "one episodes file expected"
    episodes = pq.read_table(episodes_path[0])
    lengths = episodes.column("length").to_pylist()
    start = np.concatenate([[0], np.cumsum(lengths)[:-1]]) / fps
    end = start + np.asarray(lengths) / fps
    n = len(lengths)
    for key in cameras:
        for name, values in [("chunk_index", pa.array([0] * n)), ("file_index", pa.array([0] * n)),
                             ("from_timestamp", pa.array(start)), ("to_timestamp", pa.array(end))]:
            episodes = episodes.append_column(f"videos/{key}/{name}", values)
    pq.write_table(episodes, episodes_path[0])
    info["video_path"] = VIDEO_PATH
    (dst / "meta/info.json").write_text(json.dumps(info, indent=2))
    print(f"wrote {n} episodes, {sum(lengths)} frames, {len(cameras)} AV1 cameras to {dst}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
