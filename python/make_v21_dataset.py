"""Rewrites a LeRobot v3.0 dataset in the legacy v2.1 layout, for the v2.1 reader's test:

    data/chunk-000/episode_000000.parquet        one parquet per episode
    videos/chunk-000/{key}/episode_000000.mp4     one AV1 file per episode and camera
    meta/info.json (codebase_version v2.1, v2.1 path templates, total_chunks, total_videos)
    meta/episodes.jsonl, meta/tasks.jsonl, meta/episodes_stats.jsonl (and no meta/stats.json, as v2.1)

    python python/make_v21_dataset.py --v3 ../shared/fixtures/lerobot_dataset_v3/dataset \
        --out crates/lerobot-dataset/tests/data/lerobot_v21

Each episode's video is cut out of the v3 file and re-encoded with ffmpeg's libsvtav1 as
LeRobot 2.x's encoder did (yuv420p, g=2, crf 30), so its frames differ from the v3 ones by that
encoder's loss. Needs pyarrow and an ffmpeg with libsvtav1 (Debian's).
"""
import argparse
import json
import shutil
import subprocess
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--v3", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    src, out = Path(args.v3), Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    (out / "meta").mkdir(parents=True)

    info = json.loads((src / "meta/info.json").read_text())
    fps = info["fps"]
    episodes = pq.read_table(next((src / "meta/episodes").glob("*/*.parquet"))).to_pylist()
    data = pq.read_table(src / "data/chunk-000/file-000.parquet")
    tasks = pq.read_table(src / "meta/tasks.parquet").to_pylist()
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]

    with open(out / "meta/episodes.jsonl", "w") as f:
        for ep in episodes:
            f.write(json.dumps({"episode_index": ep["episode_index"], "tasks": ep["tasks"], "length": ep["length"]}) + "\n")
    with open(out / "meta/tasks.jsonl", "w") as f:
        for t in tasks:
            f.write(json.dumps({"task_index": t["task_index"], "task": t["__index_level_0__"]}) + "\n")
    with open(out / "meta/episodes_stats.jsonl", "w") as f:
        for ep in episodes:
            stats = {}
            for k, v in ep.items():
                if k.startswith("stats/"):
                    _, feat, stat = k.split("/")
                    if stat in ("min", "max", "mean", "std", "count"):
                        stats.setdefault(feat, {})[stat] = v
            f.write(json.dumps({"episode_index": ep["episode_index"], "stats": stats}) + "\n")

    for ep in episodes:
        i = ep["episode_index"]
        rows = data.filter(pc.equal(data["episode_index"], i))
        d = out / "data/chunk-000"
        d.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, d / f"episode_{i:06d}.parquet")
        for key in video_keys:
            vsrc = src / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"])
            vdir = out / "videos/chunk-000" / key
            vdir.mkdir(parents=True, exist_ok=True)
            start = ep[f"videos/{key}/from_timestamp"]
            subprocess.run(
                ["ffmpeg", "-v", "error", "-y", "-i", str(vsrc), "-ss", f"{start:.6f}", "-frames:v", str(ep["length"]),
                 "-c:v", "libsvtav1", "-g", "2", "-crf", "30", "-pix_fmt", "yuv420p", "-r", str(fps), "-an",
                 str(vdir / f"episode_{i:06d}.mp4")],
                check=True,
            )

    info["codebase_version"] = "v2.1"
    info["total_chunks"] = 1
    info["total_videos"] = len(video_keys) * len(episodes)
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4" if video_keys else None
    for k in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(k, None)
    (out / "meta/info.json").write_text(json.dumps(info, indent=4))
    # No meta/stats.json: v2.1 readers aggregate the per-episode stats (LeRobot's aggregate_stats).


if __name__ == "__main__":
    main()
