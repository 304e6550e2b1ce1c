"""Whether a peer is linked to every peer its hub links: a half-mesh said, not silent.

Peers exchange data over direct links only: a router does not relay between two peers
(Zenoh routes peer to peer), so two peers on hosts that cannot open a link to each other
never hear each other, while both still hear the hub. Nothing in Zenoh says so. The hub
(the sim's router, shared/mesh/session.py) serves its admin space read-only; every peer
session asks it every `CHECK_PERIOD_S` which peers it links, and logs once, as one line
naming the host, each peer the hub links and this one does not (after `GRACE_S`: gossip
takes a moment to link a newcomer), and once more when the two are linked again.

A link that a cut closed on one side only is mended here too. Zenoh's gossip tries to
link two peers only when one hears of the other over a new link; a peer that dials back
while the far side still holds the dead link (until its own lease runs out) is refused
(`MAX_LINKS`), and nothing tries again. So a peer that misses, for `REPAIR_AFTER_S`, a
peer its hub links opens a gossip probe: a short-lived session that listens nowhere and
links to the hub and from there to every peer, handing each the others' addresses over a
new link, which is what makes Zenoh dial again. Probes back off (`REPAIR_BACKOFF_S`) while
the two stay unlinked (hosts that truly cannot reach each other); their ids begin with
`PROBE_ZID_PREFIX`, so that no watch takes one for a peer it should link.

A request that found no reply says, beside its own words, which peers this process
cannot reach (`hint()`), so a mission waiting for a service on such a host names it.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
import weakref

import zenoh

CHECK_PERIOD_S = 2.0
GRACE_S = 3.5
QUERY_TIMEOUT_S = 1.5
REPAIR_AFTER_S = 2.0
REPAIR_BACKOFF_S = (2.0, 4.0, 8.0, 16.0, 30.0)
PROBE_LINGER_S = 3.0
PROBE_ZID_PREFIX = "feed"
STOP_TIMEOUT_S = 5.0  # a probe's open and close, the admin query's timeout, with room
log = logging.getLogger("wheelmesh.reach")
_WATCHES: weakref.WeakSet[ReachWatch] = weakref.WeakSet()


def peers_of_router(report: dict) -> dict[str, str]:
    """The peers a router's admin report (`@/<zid>/router`) links, zid -> the host it
    sees each at (its link's far end)."""
    peers = {}
    for entry in report.get("sessions", []):
        if entry.get("whatami") != "peer":
            continue
        links = entry.get("links") or [{}]
        zid = str(entry.get("peer"))
        if not zid.startswith(PROBE_ZID_PREFIX):
            peers[zid] = _host_of(str(links[0].get("dst", "")))
    return peers


def _host_of(locator: str) -> str:
    address = locator.partition("/")[2]
    host = address.rpartition(":")[0] or address
    return host.strip("[]") or "an unknown host"


class ReachWatch:
    """Compares, every few seconds, the peers `session` links with those its routers link."""

    def __init__(self, session: zenoh.Session, *, endpoints: list[str], probe_config: str | None = None):
        self.session = session
        self.endpoints = endpoints
        self.probe_config = probe_config  # the session's config as JSON, for its gossip probes
        self.me = str(session.info.zid())
        self.missing_since: dict[str, float] = {}
        self.reported: dict[str, str] = {}  # zid -> host: said, and not linked since
        self.probes = 0  # probes opened since every peer the hub links was last linked here
        self.next_probe = 0.0
        self._lock = threading.Lock()
        self._probing = threading.Event()  # a probe is open
        self._stopped = threading.Event()
        self._threads: list[threading.Thread] = []
        _WATCHES.add(self)

    def start(self) -> None:
        self._start_thread(self._run, "zenoh-reach")

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> None:
        """End the checks and any probe, and wait for their threads: one left inside Zenoh
        (a probe's session, the admin query) as the interpreter ends aborts the process
        (SIGABRT, "FATAL: exception not rethrown"; seen at a service's stop after a cut)."""
        self._stopped.set()
        deadline = time.monotonic() + timeout
        for thread in list(self._threads):
            thread.join(max(0.0, deadline - time.monotonic()))

    def _start_thread(self, target, name: str, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads = [t for t in self._threads if t.is_alive()] + [thread]
        thread.start()

    def _run(self) -> None:
        while not self._stopped.is_set() and not self.session.is_closed():
            try:
                self.check()
            except Exception as exc:  # a session closing under the query: the end
                if not self.session.is_closed():
                    log.debug("reach check failed: %s", exc)
            self._stopped.wait(CHECK_PERIOD_S)

    def check(self, now: float | None = None) -> None:
        hub_peers = self._hub_peers()
        mine = {str(zid) for zid in self.session.info.peers_zid()}
        now = time.monotonic() if now is None else now
        self.compare(hub_peers, mine, now)
        unlinked = self.repair_due(now)
        if unlinked and self.probe_config is not None and not self._probing.is_set():
            # On a thread of its own: opening it can wait on peers it cannot reach, and the
            # checks (and their warning) go on meanwhile.
            self._probing.set()
            self._start_thread(self._probe, "zenoh-reach-probe", unlinked)

    def repair_due(self, now: float) -> list[str]:
        """The peers missed for `REPAIR_AFTER_S` if a probe is due now (backing off while
        they stay unlinked), else []."""
        with self._lock:
            unlinked = sorted(zid for zid, since in self.missing_since.items() if now - since >= REPAIR_AFTER_S)
            if not unlinked:
                self.probes, self.next_probe = 0, 0.0
                return []
            if now < self.next_probe:
                return []
            self.next_probe = now + REPAIR_BACKOFF_S[min(self.probes, len(REPAIR_BACKOFF_S) - 1)]
            self.probes += 1
            return unlinked

    def _probe(self, unlinked: list[str]) -> None:
        """Open a gossip probe, let it link to the peers (or `PROBE_LINGER_S` pass), close it."""
        config = zenoh.Config.from_json5(self.probe_config)
        config.insert_json5("id", json.dumps(PROBE_ZID_PREFIX + uuid.uuid4().hex[len(PROBE_ZID_PREFIX):]))
        config.insert_json5("listen/endpoints", "[]")  # dialled by no one: it only dials
        config.insert_json5("adminspace/enabled", "false")
        log.info("no link to peer(s) %s for %g s or more: a gossip probe hands them this peer's address again",
                 " ".join(zid[:8] for zid in unlinked), REPAIR_AFTER_S)
        try:
            probe = zenoh.open(config)
        except Exception as exc:  # noqa: BLE001  (zenoh's own error: the next check tries again)
            log.debug("the gossip probe did not open: %s", exc)
            self._probing.clear()
            return
        try:
            deadline = time.monotonic() + PROBE_LINGER_S
            wanted = {self.me, *unlinked}
            while time.monotonic() < deadline and not self._stopped.is_set() and not self.session.is_closed():
                if wanted <= {str(zid) for zid in probe.info.peers_zid()}:
                    time.sleep(0.2)  # its linkstate on those links is sent on linking; let it go out
                    break
                time.sleep(0.05)
        finally:
            probe.close()
            self._probing.clear()

    def compare(self, hub_peers: dict[str, str], mine: set[str], now: float) -> None:
        missing = {zid: host for zid, host in hub_peers.items() if zid != self.me and zid not in mine}
        with self._lock:
            for zid in list(self.missing_since):
                if zid not in missing:
                    del self.missing_since[zid]
            for zid, host in list(self.reported.items()):
                if zid in mine:
                    del self.reported[zid]
                    log.info("linked to peer %s on %s again", zid[:8], host)
                elif zid not in hub_peers:
                    del self.reported[zid]  # gone from the mesh altogether
            newly: dict[str, list[str]] = {}
            for zid, host in missing.items():
                since = self.missing_since.setdefault(zid, now)
                if now - since >= GRACE_S and zid not in self.reported:
                    self.reported[zid] = host
                    newly.setdefault(host, []).append(zid[:8])
        for host, zids in newly.items():
            log.warning("no link to %d peer(s) on %s (%s), which the hub %s links: neither side hears what the "
                        "other publishes. Each host must reach the address the other listens on: start the "
                        "services with --listen tcp/<their host's address>:0, or as clients of the hub "
                        "(--zenoh-mode client)", len(zids), host, " ".join(zids), ", ".join(self.endpoints))

    def unreachable(self) -> dict[str, str]:
        with self._lock:
            return dict(self.reported)

    def _hub_peers(self) -> dict[str, str]:
        peers: dict[str, str] = {}
        for router in self.session.info.routers_zid():
            # Unconsolidated, as every query of the mesh's (bus.UNCONSOLIDATED says why).
            for reply in self.session.get(f"@/{router}/router", timeout=QUERY_TIMEOUT_S,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                try:
                    peers |= peers_of_router(json.loads(reply.ok.payload.to_bytes()))
                except ValueError:
                    continue
        return peers


def watch_reach(session: zenoh.Session, config: zenoh.Config) -> None:
    """Start a ReachWatch for a peer session (a client reaches all through its router;
    a router is the hub)."""
    try:
        mode = json.loads(config.get_json("mode"))
        endpoints = json.loads(config.get_json("connect/endpoints")) or []
    except Exception:
        return
    if mode in (None, "peer") and endpoints:
        ReachWatch(session, endpoints=[str(e) for e in endpoints], probe_config=str(config)).start()


def stop_watching(session: zenoh.Session) -> None:
    """Stop the watch of `session` (before it closes), its threads ended."""
    for watch in list(_WATCHES):
        if watch.session is session:
            watch.stop()


def hint() -> str:
    """What this process's peer sessions cannot reach, as a clause ('' if nothing)."""
    hosts = sorted({host for watch in list(_WATCHES) for host in watch.unreachable().values()})
    if not hosts:
        return ""
    return f"; this host has no link to the peers on {', '.join(hosts)} (see the warning above)"
