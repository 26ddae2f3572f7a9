"""TensorBoard's view of a run's event files, read without TensorBoard: what a resumed run must show once."""

from __future__ import annotations

import struct
from pathlib import Path


def tb_scalars(tb_dir: Path) -> dict[tuple[str, int], list[float]]:
    """(tag, step) -> the values TensorBoard shows there. TensorBoard reads a run's event files in name order, and a
    `SessionLog.START` event at step s (tensorboardX's `purge_step`) discards every event read before it at a step
    >= s."""
    from tensorboardX.proto import event_pb2

    shown: dict[tuple[str, int], list[float]] = {}
    for path in sorted(Path(tb_dir).glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])  # length, its crc, the event, its crc
            i += 12 + n + 4
            if event.HasField("session_log") and event.session_log.status == event_pb2.SessionLog.START:
                shown = {k: v for k, v in shown.items() if k[1] < event.step}
            for value in event.summary.value:
                shown.setdefault((value.tag, event.step), []).append(value.simple_value)
    return shown
