"""The demos in LeRobot's format, read back by a reader written from README's description of
LeRobotDataset v3.0 (not from lerobot_format.export_lerobot): every frame's state, action and task, the
episode index ranges, the video frame counts, and the pixels within the codec's error."""
import json
import os

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

import demos
import lerobot_format


def read_lerobot(root):
    """README's layout: meta/info.json (templates, totals, features), meta/tasks.parquet (task
    strings -> task_index), meta/episodes/chunk-000/file-000.parquet (one row per episode, its data
    and video ranges), data/... (one row per frame), videos/<key>/... (one mp4 per camera)."""
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    fill = lambda template, **kw: os.path.join(root, template.format(chunk_index=0, file_index=0, **kw))
    tasks = pq.read_table(os.path.join(root, "meta", "tasks.parquet")).to_pydict()
    task_of = dict(zip(tasks["task_index"], tasks["task"]))
    frames = pq.read_table(fill(info["data_path"])).to_pydict()
    episodes = pq.read_table(os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pydict()
    videos = {}
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            with av.open(fill(info["video_path"], video_key=key)) as container:
                videos[key] = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    return info, task_of, frames, episodes, videos


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("lr")
    data = demos.generate_demos("stack", range(3), setting="plus", plus_p=0.5)
    lerobot_format.export_lerobot(data, str(d / "ds"))
    return data, read_lerobot(str(d / "ds"))


def test_the_export_holds_every_frame_state_action_and_task(exported):
    data, (info, task_of, frames, episodes, videos) = exported
    N, E = len(data["actions"]), len(data["instructions"])
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "ur7e"
    assert (info["total_episodes"], info["total_frames"], info["splits"]) == (E, N, {"train": f"0:{E}"})
    assert np.allclose(np.array(frames["observation.state"]), data["state"], atol=0)          # float32 both
    assert np.allclose(np.array(frames["action"]), data["actions"], atol=0)
    assert [task_of[t] for t in frames["task_index"]] == list(data["instructions"][data["episode"]])
    assert frames["index"] == list(range(N)) and frames["episode_index"] == data["episode"].tolist()
    for e in range(E):
        lo, hi = episodes["dataset_from_index"][e], episodes["dataset_to_index"][e]
        assert frames["episode_index"][lo:hi] == [e] * (hi - lo) == [e] * episodes["length"][e]
        assert frames["frame_index"][lo:hi] == list(range(hi - lo)) and episodes["tasks"][e] == [data["instructions"][e]]
        assert np.allclose(frames["timestamp"][lo:hi], np.arange(hi - lo) / 10, atol=1e-6)
    assert set(info["features"]) >= {"observation.state", "action", "observation.images.front",
                                     "observation.images.wrist", "timestamp", "frame_index", "episode_index",
                                     "index", "task_index"}


def test_the_videos_hold_every_frame_within_the_codecs_error(exported):
    data, (info, _, frames, episodes, videos) = exported
    for v, cam in enumerate(lerobot_format.CAMERAS):
        key = f"observation.images.{cam}"
        assert videos[key].shape == data["images"][:, v].shape                                 # every frame, 64x64
        ft = info["features"][key]["info"]
        assert (ft["video.codec"], ft["video.pix_fmt"]) == ("h264", "yuv420p")
        err = np.abs(videos[key].astype(int) - data["images"][:, v]).mean()
        # These scenes are perturbed in half their dimensions (pixel noise, textures): ~6 grey levels of 255,
        # nearly all of it yuv420p's colour at half resolution (crf 0 still gives 5.9); README's 1000 stack
        # demos, perturbed as training perturbs them, come out at 2.6 and 2.2.
        assert err < 8.0, err
        for e in range(len(episodes["episode_index"])):                                         # timestamps -> frames
            first = round(episodes[f"videos/{key}/from_timestamp"][e] * info["fps"])
            last = round(episodes[f"videos/{key}/to_timestamp"][e] * info["fps"])
            assert (first, last) == (episodes["dataset_from_index"][e], episodes["dataset_to_index"][e])
