"""Per-run MCAP log of a recording (opens in Foxglove), and its summary.

    python -m pipeline.mcap_log datasets/overtake-demos/logs/<run>.mcap

Channels (JSON messages, JSON-schema schemas): ``/ego_state``, ``/agent_action``,
``/guide_action``, ``/intervention`` (start and end events with their reason),
``/reward_terms`` and ``/episode_outcome``. Messages are flushed after every episode; a log cut
off by a crash is still read up to its last complete record.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from mcap.reader import NonSeekingReader
from mcap.writer import Writer

TOPICS = {
    "/ego_state": "Ego kinematics, the scenario's observation.state fields",
    "/agent_action": "The action the agent proposed (a_RL); absent in demonstrations",
    "/guide_action": "The guide's action (a_H) and whether it was in control",
    "/intervention": "Start and end of a takeover, with its reason",
    "/reward_terms": "The itemised reward of the step",
    "/episode_outcome": "How the episode ended, with its intervention counts",
}


class McapLog:
    def __init__(self, path: Path, fps: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="pta-rlhg")
        self._channels = {}
        for topic, description in TOPICS.items():
            schema = {"type": "object", "title": topic.strip("/"), "description": description}
            schema_id = self._writer.register_schema(
                name=topic.strip("/"), encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id
            )
        self._period_ns = int(1e9 / fps)
        self._tick = 0

    def write(self, topic: str, message: dict, advance: bool = False) -> None:
        time_ns = self._tick * self._period_ns
        self._writer.add_message(
            self._channels[topic],
            log_time=time_ns,
            data=json.dumps(message).encode(),
            publish_time=time_ns,
        )
        if advance:
            self._tick += 1

    def move_to(self, path: Path) -> None:
        """Move the log while it is being written (same filesystem: the open file follows)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path.replace(path)
        self.path = path

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


def read_messages(path: Path):
    """(topic, message) pairs, tolerating a log whose writer was killed."""
    with Path(path).open("rb") as stream:
        reader = NonSeekingReader(stream, validate_crcs=False)
        try:
            for _, channel, message in reader.iter_messages():
                yield channel.topic, json.loads(message.data)
        except Exception:  # noqa: BLE001 - a truncated tail ends the log
            return


def summarize(path: Path) -> dict:
    episodes, starts, reasons, durations, guides = 0, 0, Counter(), [], set()
    open_starts = {}
    for topic, message in read_messages(path):
        if topic == "/episode_outcome":
            episodes += 1
            guides.add(message["guide"])
        elif topic == "/intervention":
            key = message["episode"]
            if message["event"] == "start":
                starts += 1
                reasons[message["reason"]] += 1
                open_starts[key] = message["step"]
            elif key in open_starts:
                durations.append(message["step"] - open_starts.pop(key))
    return {
        "episodes": episodes,
        "interventions": starts,
        "reasons": dict(reasons),
        "mean_intervention_steps": sum(durations) / len(durations) if durations else 0.0,
        "guides": sorted(guides),
    }


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m pipeline.mcap_log PATH.mcap")
    path = Path(sys.argv[1])
    if not path.is_file():
        raise SystemExit(f"no MCAP log at {path}")
    summary = summarize(path)
    print(
        f"{path.name}: {summary['episodes']} episodes, {summary['interventions']} interventions "
        f"({', '.join(f'{k}: {v}' for k, v in summary['reasons'].items()) or 'none'}), "
        f"mean duration {summary['mean_intervention_steps']:.1f} steps, "
        f"guide: {', '.join(summary['guides'])}"
    )


if __name__ == "__main__":
    main()
