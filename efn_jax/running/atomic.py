"""Files written atomically: into a temporary file beside the target, flushed to disk, then renamed over it, so
that a process stopped at any moment leaves the old file or the new one, never a part of one."""
from __future__ import annotations

import json
import os
import secrets


def write_text(path: str, text: str) -> None:
    """``text`` into ``path`` atomically (the file gets the mode a plain ``open`` gives: 0o666 less the umask)."""
    directory = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_json(path: str, obj, indent: int | None = 1) -> None:
    """``obj`` as JSON into ``path`` atomically."""
    write_text(path, json.dumps(obj, indent=indent) + "\n")
