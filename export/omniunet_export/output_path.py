"""Where ``omniunet-export`` writes: refused before any slow work when the export could not
complete there or would overwrite its own input (all run here: tests/export/test_export.py)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from omniunet_edge.errors import ExportError
from omniunet_edge.files import FileRefused, check_output_place, within


def check_out_path(out_path: str | Path, checkpoint: str | Path | None = None,
                   int8_frames: str | Path | None = None) -> Path:
    """Refuse, before any slow work, an output the export could not complete or that would
    overwrite its own input: not ``.onnx``; an existing folder, FIFO, device or socket (also
    through a symlink); the checkpoint itself; a path inside the ``int8_frames`` folder; a
    folder that cannot be made or written. A missing parent folder is made later.

    Raises:
        ExportError: one line naming the path and the reason.
    """
    out = Path(out_path)
    if out.suffix.lower() != ".onnx":
        raise ExportError(f"output {out}: the exported model must end in .onnx, got {out.suffix or '(none)'}")
    real = Path(os.path.realpath(out))
    try:
        st = real.stat()
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise ExportError(f"output {out}: {real.parent} is not a folder") from None
    except OSError as exc:
        raise ExportError(f"output {out}: {exc.strerror or exc}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise ExportError(f"output {out} exists and is {kind}")
    if checkpoint is not None and within(out, checkpoint):
        raise ExportError(f"output {out} is the checkpoint itself: refusing to overwrite the input")
    if int8_frames is not None and within(out, int8_frames):
        raise ExportError(f"output {out} is inside the --int8-frames folder {int8_frames}: refusing to write"
                          " into the input")
    try:
        check_output_place(real.parent)
    except FileRefused as exc:
        raise ExportError(f"output {out}: {exc.reason}") from None
    return out
