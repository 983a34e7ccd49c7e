"""docs/keys.md, rendered from the topic table (`bellabot keys --write docs/keys.md`; a test
keeps it current). The table says what each key is; this module only lays it out."""

from __future__ import annotations

from bellabot.common.wire.topics import TOPICS, Kind, Priority, Topic

_INTRO = """# bellabot zenoh keys

Generated from the topic table `bellabot.common.wire.topics` (`bellabot keys --write
docs/keys.md`): the one table of key → payload model → congestion, priority and reliability that
publishers, subscribers, the laptop tools and the router's access control all read.

Every key is `bellabot/<rig>/<service>/<topic>` (one rig name per rig, so several rigs can share
one zenoh network). Payloads are msgpack maps of the pydantic models in
`bellabot.common.wire.messages`, each carrying its schema version in the field `v`, validated on
receive (a bad payload is counted in the receiver's health as `rejected`, logged rate-limited,
and dropped). Times `t_ns` are wall clock (`time.time_ns()`).

Commands (`whiskers/cmd`, `deap/cmd`, `neck/cmd`, `camera/cmd` and the `…/ctl` queries) carry
their sender's stamp: `sender` (`service@host#nonce`, unique per process start), `sender_seq`
(rising per sender) and `sent_t_ns`. A receiver refuses an unstamped command, one sent more than
1 s before or after its own clock, and one whose sequence number is not above the last it
accepted from that sender (a replay); each refusal is counted in its health (`refused_stale`,
`refused_replayed`, `refused_unstamped`) and logged rate-limited (`bellabot.common.wire.commands`).

Congestion control: **block** for what must arrive (commands, contacts, replies, records,
errors), **drop** for streams (a slow subscriber must never stall the 500 Hz path; streams carry
sequence numbers, and gaps are counted).
"""

_CYCLE = """
## The cycle on the wire

1. `ctl start` (query) → orchestrator: BASELINE once (neck to a pose 50 mm back, `deap/cmd`
   whisk → `deap/state` whisking, `whiskers/cmd` baseline → `whiskers/status` baseline ready),
   then per trial:
2. EXPLORE: `whiskers/cmd` arm and `deap/cmd` whisk with `arm`, together → status armed and
   a `deap/state` heard after the command with HV on in WHISK (the deap applies and states a
   new mode by an update at once); then `neck/cmd` explore.
3. `whiskers/contact` → `neck/cmd` stop, `deap/cmd` hold; the learner answers the contact on
   `learner/bias` (working the map's estimate out of the map's belief); the map publishes the
   same estimate on `map/estimate` for the record.
4. RECOIL: `neck/cmd` move back 10 mm along the head axis. ORIENT: the camera turns (from there)
   to look at the target taken at the fixed depth, in the head frame as it was at the contact.
5. CAPTURE: `camera/cmd` → `camera/observation` (error e = centre − ball, mm) → the learner
   learns and publishes `learner/update`, then checkpoints.
6. RESET: `neck/cmd` back to the start pose; `orchestrator/trial` record.
"""

_CHANGES = """## Changes

Keys and payload fields that changed, with why: [keys-changes.md](keys-changes.md)."""


def _row(topic: Topic) -> str:
    path = topic.path.replace("{", "<").replace("}", ">")
    model = topic.model.__name__ if topic.model else "—"
    if topic.kind is Kind.QUERY:
        request = topic.model.__name__ if topic.model else "(empty)"
        model = f"{request} → {topic.reply.__name__ if topic.reply else '—'}"
        qos = "query"
    elif topic.kind is Kind.TOKEN:
        qos = "token"
    else:
        qos = topic.congestion.value + (", seq gaps counted" if topic.sequenced else "")
        if topic.priority is not Priority.DATA:
            qos += f", priority {topic.priority.value}"
    publishers = ", ".join(topic.publishers)
    if topic.kind is Kind.QUERY:
        publishers = f"(queryable) {publishers}"
    cells = (f"`{path}`", publishers, topic.subscribers, f"`{model}`: {topic.payload}")
    return "| " + " | ".join((*cells, topic.rate, qos)) + " |"


def render_keys_doc() -> str:
    lines = [
        _INTRO,
        "| key | publisher | subscribers | payload | rate | congestion |",
        "|---|---|---|---|---|---|",
        *(_row(topic) for topic in TOPICS),
        _CYCLE,
        _CHANGES,
    ]
    return "\n".join(lines) + "\n"
