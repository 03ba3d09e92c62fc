"""Reading what a test's recorder wrote: the messages of some topics, decoded, by topic path."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from bris.schemas.topics import Topic
from bris.services.recorder.tools import RecordingReader
from bris.shared import codec


def recorded(files: Iterable[Path], topics: Iterable[Topic[Any]], rig: str) -> dict[str, list[Any]]:
    """Every message of ``topics`` in the MCAP ``files``, in file order, by topic path."""
    wanted = {t.key(rig): t for t in topics}
    out: dict[str, list[Any]] = defaultdict(list)
    for path in files:
        with path.open("rb") as stream:
            for entry in RecordingReader(stream).entries():
                topic = wanted.get(entry.channel.topic)
                if topic is not None:
                    out[topic.path].append(codec.decode(topic.model, entry.message.data))
    return out
