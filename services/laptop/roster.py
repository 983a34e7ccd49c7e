"""`bellabot list`: who is alive on the network (liveliness tokens) and how each one is doing
(its latest health message), as table rows per rig and host."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from rich.table import Table

from bellabot.common.wire.messages import HealthMsg


@dataclass(frozen=True, order=True)
class Instance:
    """One running service: a liveliness token `bellabot/<rig>/alive/<service>/<host>/<session>`."""

    rig: str
    host: str
    service: str


@dataclass(frozen=True)
class Heard:
    health: HealthMsg
    received_s: float


@dataclass(frozen=True)
class Row:
    instance: Instance
    health: HealthMsg | None
    age_s: float | None


def health_instance(rig: str, health: HealthMsg) -> Instance:
    return Instance(rig, health.host, health.service)


def rows(alive: Iterable[Instance], heard: Mapping[Instance, Heard], now_s: float) -> list[Row]:
    """One row per alive instance, sorted by rig, host and service; health if heard."""
    table = []
    for instance in sorted(set(alive)):
        last = heard.get(instance)
        if last is None:
            table.append(Row(instance, None, None))
        else:
            table.append(Row(instance, last.health, max(0.0, now_s - last.received_s)))
    return table


def missing_health(alive: Iterable[Instance], heard: Mapping[Instance, Heard]) -> set[Instance]:
    return {instance for instance in alive if instance not in heard}


def _uptime(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def table(rows_: list[Row], title: str = "bellabot services") -> Table:
    view = Table(title=title, title_justify="left")
    for column in ("rig", "host", "service", "pid", "uptime", "in", "out", "rejected", "gaps"):
        view.add_column(column, justify="right" if column in ("in", "out") else "left")
    view.add_column("router")
    view.add_column("health age")
    for row in rows_:
        instance, health = row.instance, row.health
        if health is None:
            numbers = ["-"] * 6
            router, age = "-", "no health yet"
        else:
            numbers = [
                str(health.pid),
                _uptime(health.uptime_s),
                str(health.messages_in),
                str(health.messages_out),
                str(health.rejected),
                str(health.seq_gaps),
            ]
            if instance.service == "router":
                router = "(is one)"
            else:
                router = "yes" if health.router_connected else "NO"
            age = f"{row.age_s:.1f} s"
        view.add_row(instance.rig, instance.host, instance.service, *numbers, router, age)
    return view
