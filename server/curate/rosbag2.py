"""rosbag2 folders: a directory with ``metadata.yaml`` and its MCAP storage files.

``ros2 bag info``/``ros2 bag play`` and rosbags' folder reader open a bag by its directory.
:func:`write_metadata` describes MCAP files already written into a folder (rosbag2's
``metadata.yaml`` version 5, the Humble form, storage ``mcap``, CDR); :func:`storage_files`
reads one back and lists its storage files in order, for import.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

METADATA = "metadata.yaml"
VERSION = 5  # rosbag2 Humble; later readers (and rosbags) read it too


class Rosbag2Error(ValueError):
    """The folder is not a rosbag2 bag this code can read."""


def is_bag_dir(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / METADATA).is_file()


def _file_info(path: Path) -> tuple[dict[str, tuple[str, int]], int, int, int]:
    """topic -> (type, count), message count, first and last log time of one MCAP file."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise Rosbag2Error(f"{path} has no MCAP summary")
    st = summary.statistics
    topics = {c.topic: (summary.schemas[c.schema_id].name, int(st.channel_message_counts.get(c.id, 0)))
              for c in summary.channels.values()}  # fmt: skip
    return topics, int(st.message_count), int(st.message_start_time), int(st.message_end_time)


def write_metadata(folder: Path, files: list[Path]) -> dict[str, Any]:
    """Write ``folder/metadata.yaml`` for ``files`` (MCAP, inside ``folder``, in play order)."""
    import yaml

    folder = Path(folder)
    topics: dict[str, list[Any]] = {}
    entries, total, start, end = [], 0, None, None
    for path in files:
        tps, count, t0, t1 = _file_info(path)
        for name, (msgtype, n) in tps.items():
            topics.setdefault(name, [msgtype, 0])[1] += n
        total += count
        start = t0 if start is None else min(start, t0)
        end = t1 if end is None else max(end, t1)
        entries.append({"path": path.name, "starting_time": {"nanoseconds_since_epoch": t0},
                        "duration": {"nanoseconds": t1 - t0}, "message_count": count})  # fmt: skip
    info = {
        "version": VERSION, "storage_identifier": "mcap",
        "duration": {"nanoseconds": (end or 0) - (start or 0)},
        "starting_time": {"nanoseconds_since_epoch": start or 0}, "message_count": total,
        "topics_with_message_count": [
            {"topic_metadata": {"name": name, "type": msgtype, "serialization_format": "cdr",
                                "offered_qos_profiles": ""}, "message_count": n}
            for name, (msgtype, n) in sorted(topics.items())],
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [p.name for p in files], "files": entries,
    }  # fmt: skip
    text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
    (folder / METADATA).write_text(text)
    return info


def storage_files(folder: Path) -> list[Path]:
    """The storage files of the bag in ``folder``, in the order ``metadata.yaml`` lists them."""
    import yaml

    folder = Path(folder)
    try:
        doc = yaml.safe_load((folder / METADATA).read_text())
        info = doc["rosbag2_bagfile_information"]
        names = [str(p) for p in info["relative_file_paths"]]
        storage = str(info.get("storage_identifier", ""))
    except FileNotFoundError:
        raise Rosbag2Error(f"{folder} is a directory without {METADATA}; it is not a rosbag2 bag") from None
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise Rosbag2Error(f"{folder / METADATA} is not a rosbag2 metadata file: {exc}") from None
    if storage != "mcap":
        raise Rosbag2Error(f"{folder} uses storage {storage!r}; only MCAP bags can be read"
                           " (convert with `ros2 bag convert` to storage mcap)")  # fmt: skip
    if str(info.get("compression_mode", "") or "") not in ("", "none", "None"):
        raise Rosbag2Error(f"{folder} is compressed per {info['compression_mode']}; decompress it first")
    files = []
    for name in names:
        path = (folder / name).resolve()
        if folder.resolve() not in path.parents:
            raise Rosbag2Error(f"{METADATA} names {name!r}, outside the bag folder")
        if not path.is_file():
            raise Rosbag2Error(f"{folder} lacks its storage file {name}")
        files.append(path)
    if not files:
        raise Rosbag2Error(f"{folder / METADATA} lists no storage files")
    return files


def write_bag(folder: Path, write_mcap: Any, overwrite: bool = False) -> Any:
    """Make the rosbag2 folder ``folder``: ``write_mcap(path)`` writes its one storage file
    ``<folder name>_0.mcap`` (and returns its result), then ``metadata.yaml`` describes it.

    The folder is built under a temporary name and renamed into place when complete.
    """
    import os
    import shutil

    folder = Path(folder)
    if folder.exists():
        if not overwrite:
            raise Rosbag2Error(f"{folder} already exists (use --force to replace it)")
        if not is_bag_dir(folder):
            raise Rosbag2Error(f"{folder} exists and is not a rosbag2 folder; not replacing it")
    tmp = folder.with_name(f".{folder.name}.part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        storage = tmp / f"{folder.name}_0.mcap"
        result = write_mcap(storage)
        write_metadata(tmp, [storage])
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return result
