"""AV1 clips for `avavla data decode-bench` (README's "Streaming video datasets"): the camera
frames of a LeRobot PNG dataset (for example `avavla sim demos --image-size 256`) encoded the
way lerobot encodes a video feature (PyAV, libsvtav1, yuv420p, g=2, crf=30: lerobot's
`encode_video_frames` defaults), one MP4 per camera, episodes back to back as in a v3.0
packed file; then PyAV's own decode rate of each clip on one thread (what lerobot's `pyav`
backend runs: libdav1d and swscale's rgb24), for the table beside avavla's.

  python benches/av1_clips.py SRC_DATASET OUT_DIR [FRAMES (default 600)]
(a venv with `pip install av pyarrow pillow`; any Python >= 3.9)
"""

import io
import sys
import time
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
from PIL import Image


def camera_frames(src, frames):
    """{camera: [HxWx3 u8]} of the first `frames` rows of the dataset's data files."""
    out = {}
    for path in sorted((src / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        for key in (c for c in table.column_names if c.startswith("observation.images.")):
            images = out.setdefault(key, [])
            for cell in table.column(key).to_pylist():
                if len(images) < frames:
                    images.append(np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB")))
        if all(len(v) >= frames for v in out.values()) and out:
            break
    return out


def encode(images, path, fps=10):
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libsvtav1", rate=fps, options={"g": "2", "crf": "30"})
        stream.codec_context.pix_fmt = "yuv420p"
        stream.codec_context.height, stream.codec_context.width = images[0].shape[:2]
        for img in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def pyav_rate(path, seconds=2.0):
    """Frames per second decoding the whole clip to rgb24, pass after pass, one thread."""
    start, decoded = time.perf_counter(), 0
    while decoded == 0 or time.perf_counter() - start < seconds:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.codec_context.thread_count = 1
            for frame in container.decode(stream):
                frame.to_ndarray(format="rgb24")
                decoded += 1
    return decoded / (time.perf_counter() - start)


def main(src, out, frames):
    out.mkdir(parents=True, exist_ok=True)
    print("| file | size | frames | decoder | frames/s (1 thread) |\n|---|---|---|---|---|")
    for key, images in camera_frames(src, frames).items():
        path = out / f"{key.removeprefix('observation.images.')}.mp4"
        encode(images, path)
        h, w = images[0].shape[:2]
        print(f"| {path} | {w}x{h} | {len(images)} | PyAV {av.__version__} (libdav1d) | {pyav_rate(path):.0f} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 600)
