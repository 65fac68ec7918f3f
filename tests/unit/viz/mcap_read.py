"""Read a recording back as Foxglove would: every message decoded by the
schema stored in the file (protobuf for Foxglove's schemas, JSON for ours)."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes ``json`` channels (schema encoding ``jsonschema``)."""

    def decoder_for(
        self, message_encoding: str, schema: Schema | None
    ) -> Callable[[bytes], Any] | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


@dataclass(frozen=True)
class Recording:
    channels: dict[str, tuple[str, str, str]]
    """topic -> (schema name, schema encoding, message encoding)."""
    counts: Counter[str]
    """Messages per topic, from the file's statistics."""
    messages: list[tuple[str, int, Any]]
    """(topic, log time ns, decoded message), in log-time order."""
    metadata: dict[str, dict[str, str]]

    def of(self, topic: str) -> list[Any]:
        return [m for t, _, m in self.messages if t == topic]


def read_recording(path: Path) -> Recording:
    factories = [ProtobufDecoderFactory(), JsonDecoderFactory()]
    with Path(path).open("rb") as f:
        reader = make_reader(f, decoder_factories=factories)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {
            c.topic: (
                summary.schemas[c.schema_id].name,
                summary.schemas[c.schema_id].encoding,
                c.message_encoding,
            )
            for c in summary.channels.values()
        }
        counts = Counter(
            {
                summary.channels[cid].topic: n
                for cid, n in summary.statistics.channel_message_counts.items()
            }
        )
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    with Path(path).open("rb") as f:
        reader = make_reader(f, decoder_factories=factories)
        messages = [
            (channel.topic, message.log_time, decoded)
            for _, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=True
            )
        ]
    return Recording(channels, counts, messages, metadata)
