"""The demos in the field's dataset format: a LeRobotDataset v3.0 (README, "The field's formats").

    python demos.py --task stack --demos 1000 --export-lerobot out/lerobot_stack

What LeRobot's own code reads, written with pyarrow and PyAV (LeRobot itself needs another Python
and torch than this project pins): meta/info.json, stats.json, tasks.parquet and the episodes
table; one data parquet; one h264 mp4 per camera. tests/test_lerobot.py reads an export back with a
reader written from that spec, not from this writer.
"""
import json
import os

import numpy as np

# huggingface/lerobot's CODEBASE_VERSION whose layout export_lerobot writes (its paths, info.json keys and
# default size limits read off src/lerobot/datasets/utils.py at lerobot commit 00536c6).
LEROBOT_VERSION = "v3.0"
STATE_NAMES = ["tcp_x", "tcp_y", "tcp_z", "tcp_yaw", "gripper_opening"] + [f"joint_{i}" for i in range(1, 7)]
ACTION_NAMES = ["target_x", "target_y", "target_z", "target_yaw", "gripper_command"]
CAMERAS = ("front", "wrist")


def export_lerobot(data, folder, fps=10, crf=12):
    """The demos as a LeRobotDataset v3.0 (README, "The demos in LeRobot's format", lists the
    files): one data file, one episodes file and one mp4 per camera (h264, yuv420p; crf 12, so
    the codec's error stays a few grey levels), all episodes packed in each. nanoVLA-only columns:
    the expert phase and the grounding targets travel as extra features (nanovla.*); the clean
    twins are left out. Returns info.json's dict."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq
    ep, N = data["episode"].astype(np.int64), len(data["episode"])
    E, H, W = len(data["instructions"]), *data["images"].shape[2:4]
    tasks = sorted(set(data["instructions"].tolist()))
    starts = np.searchsorted(ep, np.arange(E))                                     # episodes are contiguous
    frame = np.arange(N) - starts[ep]
    path = lambda p: os.path.join(folder, p.format(chunk_index=0, file_index=0))
    for sub in ("data/chunk-000", "meta/episodes/chunk-000", *(f"videos/observation.images.{c}/chunk-000" for c in CAMERAS)):
        os.makedirs(os.path.join(folder, sub), exist_ok=True)
    vec = lambda x: pa.FixedSizeListArray.from_arrays(pa.array(x.astype(np.float32).ravel()), x.shape[1])
    columns = {"observation.state": vec(data["state"]), "action": vec(data["actions"]),
               "nanovla.grounding": vec(data["objects"]), "nanovla.phase": pa.array(data["phase"].astype(np.int64)),
               "timestamp": pa.array((frame / fps).astype(np.float32)), "frame_index": pa.array(frame),
               "episode_index": pa.array(ep), "index": pa.array(np.arange(N)),
               "task_index": pa.array(np.array([tasks.index(t) for t in data["instructions"]])[ep])}
    pq.write_table(pa.table(columns), path("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"))
    for v, cam in enumerate(CAMERAS):                # one mp4 per camera, every episode one after the other
        with av.open(path(f"videos/observation.images.{cam}/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.mp4"), "w") as out:
            stream = out.add_stream("libx264", rate=fps, options={"crf": str(crf), "g": "2"})
            stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
            for img in data["images"][:, v]:
                out.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
            out.mux(stream.encode())
    lengths = np.bincount(ep, minlength=E)
    rows = {"episode_index": pa.array(np.arange(E)), "tasks": pa.array([[t] for t in data["instructions"].tolist()]),
            "length": pa.array(lengths), "dataset_from_index": pa.array(starts), "dataset_to_index": pa.array(starts + lengths),
            "data/chunk_index": pa.array(np.zeros(E, np.int64)), "data/file_index": pa.array(np.zeros(E, np.int64)),
            "meta/episodes/chunk_index": pa.array(np.zeros(E, np.int64)), "meta/episodes/file_index": pa.array(np.zeros(E, np.int64))}
    for cam in CAMERAS:
        key = f"videos/observation.images.{cam}"
        rows |= {f"{key}/chunk_index": pa.array(np.zeros(E, np.int64)), f"{key}/file_index": pa.array(np.zeros(E, np.int64)),
                 f"{key}/from_timestamp": pa.array(starts / fps), f"{key}/to_timestamp": pa.array((starts + lengths) / fps)}
    pq.write_table(pa.table(rows), path("meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"))
    write_lerobot_tasks(tasks, os.path.join(folder, "meta", "tasks.parquet"))
    info = lerobot_info(data, fps, E, N, len(tasks), H, W)
    stats = {k: _stats(x) for k, x in (("observation.state", data["state"]), ("action", data["actions"]),
                                        ("nanovla.grounding", data["objects"]))}
    for v, cam in enumerate(CAMERAS):           # images: per channel, in [0, 1], shaped (3, 1, 1) as LeRobot keeps them
        s = _stats(data["images"][:, v].reshape(-1, 3) / 255.0)
        stats[f"observation.images.{cam}"] = {k: np.reshape(x, (3, 1, 1)).tolist() if k != "count" else x
                                              for k, x in s.items()}
    for name, obj in (("info.json", info), ("stats.json", stats)):
        with open(os.path.join(folder, "meta", name), "w") as f:
            json.dump(obj, f, indent=4)
    return info


def _stats(x):
    x = np.asarray(x, np.float64)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
            "count": [len(x)]}


def write_lerobot_tasks(tasks, path):
    """meta/tasks.parquet as LeRobot's pandas writes it: the task strings are the index (named
    "task"), task_index the one column; the pandas metadata lets pandas read the index back."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.table({"task_index": pa.array(np.arange(len(tasks))), "task": pa.array(tasks)})
    meta = {"index_columns": ["task"], "column_indexes": [], "creator": {"library": "pyarrow", "version": pa.__version__},
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                         "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                         "metadata": None}], "pandas_version": "2.2.3"}
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(meta)}), path)


def lerobot_info(data, fps, episodes, frames, n_tasks, H, W):
    """meta/info.json: the version, the totals, the size limits and path templates, the features."""
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
    video = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
             "info": {"video.height": H, "video.width": W, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                      "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
    features = {"observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES},
                "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": ACTION_NAMES},
                **{f"observation.images.{c}": video for c in CAMERAS},
                "nanovla.grounding": {"dtype": "float32", "shape": [data["objects"].shape[1]], "names": None},
                "nanovla.phase": scalar("int64"), "timestamp": scalar("float32"),
                **{k: scalar("int64") for k in ("frame_index", "episode_index", "index", "task_index")}}
    return {"codebase_version": LEROBOT_VERSION, "robot_type": "ur7e", "total_episodes": episodes,
            "total_frames": frames, "total_tasks": n_tasks, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{episodes}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "features": features}
