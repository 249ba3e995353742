"""The build lease: one build at a time writes a dataset location (DESIGN §7).

A lease is a claim object at ``<dataset>/.build.lock`` (host, pid, an owner id, its time to live)
made with the store's exclusive create, kept alive by a heartbeat thread, and released at the end
of the build. A claim whose heartbeat stopped (a killed build) lapses ``ttl`` seconds after its
last beat and is then taken over by the next build.

- Local disks: the claim file is created with ``O_EXCL``; a beat rewrites it; its age is the
  file's modification time. A claim of a process of this host that is gone is taken over at once.
  Taking over renames the old claim away first (one rename of it succeeds), checks that what it
  moved is the claim it judged stale (else another build took over first: it puts that claim back
  and refuses), then creates anew.
- S3: ``PutObject`` with ``If-None-Match: *`` creates it, a beat rewrites it with ``If-Match`` on its
  ETag, the release deletes it with ``If-Match``. Its age is measured by the store's clock (its
  ``Last-Modified`` against the ``Date`` of the store's answer), so the machines' clocks need not
  agree. Of two builds that find a lapsed claim, the ``If-Match`` of only one succeeds.
- Other stores: this code has no conditional create for them; a build there refuses unless it
  runs without a lease (``--no-lease``), and says so.

:meth:`BuildLease.renew` is called right before the commit: a build that lost its lease (a beat
refused: another build took it over after it lapsed) never writes ``lock.json``; and
:meth:`BuildLease.check` before every step that deletes or moves files (an abandoned build's
shards, the staging area after a commit, the reports), so such a build changes nothing more.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from email.utils import parsedate_to_datetime

from .files import bucket_key, is_local, is_s3, join, resolve, s3_client, s3_error_code, s3_os_error

LEASE_FILE = ".build.lock"
_CONFLICT = ("PreconditionFailed", "412", "ConditionalRequestConflict", "409")
DEFAULT_TTL = 60.0  # seconds a claim lives after its last heartbeat
MIN_TTL = 1.0


class BuildLocked(RuntimeError):
    """Another build holds this output (or this build lost its lease to another)."""


class LeaseUnsupported(BuildLocked):
    """The store offers no exclusive create this code uses."""


class BuildLease:
    """Context manager: claim ``location`` for a build, beat every ``ttl / 3`` seconds, release on
    exit. ``enabled=False`` makes no claim (the caller takes the risk of two builds)."""

    def __init__(self, location, ttl: float = DEFAULT_TTL, enabled: bool = True):
        if not ttl >= MIN_TTL:
            raise ValueError(f"lease ttl: must be at least {MIN_TTL} s, got {ttl!r}")
        self.location = str(location)
        self.fs, self.root = resolve(location)
        self.path = join(self.root, LEASE_FILE)
        self.ttl = float(ttl)
        self.enabled = enabled
        self.owner = uuid.uuid4().hex
        self.held = False
        self.lost: str | None = None  # why the lease was lost, once it was
        self._claim = {"host": socket.gethostname(), "pid": os.getpid(), "owner": self.owner, "ttl": self.ttl}
        self._etag: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mutex = threading.Lock()
        self._last_beat = 0.0

    # ------------------------------------------------------------------ the context

    def __enter__(self) -> "BuildLease":
        if not self.enabled:
            return self
        check_lease(self.location)
        if is_local(self.fs):
            self._acquire_local()
        else:
            self._acquire_s3()
        self.held = True
        self._last_beat = time.monotonic()
        self._thread = threading.Thread(target=self._heartbeat, name="build-lease", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if not self.held:
            return
        self.held = False
        with self._mutex:
            if self.lost:
                return
            if is_local(self.fs):
                if self._read_local().get("owner") == self.owner:
                    try:
                        os.unlink(self.path)
                    except FileNotFoundError:
                        pass
            else:
                self._release_s3()

    def _release_s3(self) -> None:
        client = s3_client(self.fs)
        bucket, key = bucket_key(self.path)
        try:
            client.delete_object(Bucket=bucket, Key=key, IfMatch=self._etag)
            return
        except Exception as exc:  # noqa: BLE001
            if s3_error_code(exc) in _CONFLICT + ("NoSuchKey", "404"):
                return  # taken over, or gone: not ours to delete
        try:  # a store without conditional deletes: delete the claim if it is still ours
            got = client.get_object(Bucket=bucket, Key=key)
            if json.loads(got["Body"].read() or b"{}").get("owner") == self.owner:
                client.delete_object(Bucket=bucket, Key=key)
        except Exception:  # noqa: BLE001 -- nothing more to do: the claim lapses after its ttl
            pass

    def check(self) -> None:
        """Raise :class:`BuildLocked` when this build has lost its lease (no beat: the heartbeat
        keeps ``lost`` current). Called before every step that deletes or moves files, so that a
        build that lost its lease changes nothing another build may rely on."""
        if self.enabled and self.lost is not None:
            raise BuildLocked(f"{self.location}: this build lost its lease ({self.lost}); it changes nothing more")

    def still_ours(self) -> bool:
        """Beat now; False when the lease is lost or the beat did not reach the store (after a
        commit: whether the clean-up may go on; it is skipped, never raised, when not). True
        without a lease."""
        if not self.enabled:
            return True
        try:
            self.renew()
        except BuildLocked:
            return False
        return True

    def renew(self) -> None:
        """Beat now and raise :class:`BuildLocked` unless the lease is still this build's (called
        right before the commit; no-op without a lease)."""
        if not self.enabled:
            return
        if not self.held:
            raise BuildLocked(f"{self.location}: this build holds no lease")
        with self._mutex:
            if self.lost is None:
                self._beat(strict=True)  # a commit needs a beat that reached the store just now
        if self.lost is not None:
            raise BuildLocked(f"{self.location}: this build lost its lease ({self.lost}); nothing was committed")

    def _heartbeat(self) -> None:
        period = self.ttl / 3
        while not self._stop.wait(period):
            with self._mutex:
                if self.lost is not None:
                    return
                self._beat()

    def _beat(self, strict: bool = False) -> None:
        """Refresh the claim; marks the lease lost when the store refuses (another build took it)
        or when no beat succeeded for longer than the ttl. ``strict``: a beat that does not reach
        the store raises :class:`BuildLocked` (one line naming its answer) instead of waiting for
        the next one."""
        try:
            ok = self._beat_local() if is_local(self.fs) else self._beat_s3()
        except Exception as exc:  # noqa: BLE001 -- a store that does not answer: try again next beat
            if strict:
                raise BuildLocked(f"{self.location}: the lease could not be renewed before the "
                                  f"commit ({type(exc).__name__}: {exc}); nothing was committed") from None
            if time.monotonic() - self._last_beat > self.ttl:
                self.lost = f"no heartbeat reached the store for {self.ttl:.0f} s ({type(exc).__name__})"
            return
        if ok:
            self._last_beat = time.monotonic()
        else:
            self.lost = "another build took the claim over"

    def _refuse(self, other: dict, age: float | None) -> BuildLocked:
        left = "" if age is None else f", its claim lapses in {max(0.0, other.get('ttl', self.ttl) - age):.0f} s"
        return BuildLocked(f"another build (host {other.get('host')}, pid {other.get('pid')}) is writing "
                           f"{self.location}{left}; wait for it, or for a killed build's claim to lapse")

    # ------------------------------------------------------------------ local disks

    def _read_local(self) -> dict:
        return _read_json(self.path)

    def _acquire_local(self) -> None:
        os.makedirs(self.root, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                other = self._read_local()
                try:
                    age = time.time() - os.stat(self.path).st_mtime
                except FileNotFoundError:
                    continue  # released meanwhile
                dead = other.get("host") == self._claim["host"] and not pid_alive(other.get("pid", -1))
                if not (dead or age > float(other.get("ttl", self.ttl))):
                    raise self._refuse(other, age) from None
                stale = f"{self.path}.stale-{self.owner}"
                try:  # one rename of the stale claim succeeds: its taker creates the next
                    os.rename(self.path, stale)
                except FileNotFoundError:
                    continue
                moved = _read_json(stale)
                if moved.get("owner") != other.get("owner"):
                    # another build took the stale claim over between our read and our rename: what
                    # we moved is its fresh claim; put it back (unless a third claim is there now)
                    try:
                        os.link(stale, self.path)
                    except FileExistsError:
                        pass
                    os.unlink(stale)
                    raise self._refuse(moved, 0.0) from None
                os.unlink(stale)
                continue
            with os.fdopen(fd, "w") as fh:
                json.dump(self._claim, fh)
            return
        raise BuildLocked(f"could not claim {self.location}")

    def _beat_local(self) -> bool:
        if self._read_local().get("owner") != self.owner:
            return False
        os.utime(self.path)
        return True

    # ------------------------------------------------------------------ S3

    def _acquire_s3(self) -> None:
        try:
            self._claim_s3()
        except BuildLocked:
            raise
        except Exception as exc:  # noqa: BLE001 -- botocore's errors: one line naming the claim object
            raise s3_os_error(exc, "claiming the build lease", self.path) from None

    def _claim_s3(self) -> None:
        client = s3_client(self.fs)
        bucket, key = bucket_key(self.path)
        body = json.dumps(self._claim).encode()
        for _ in range(3):
            try:
                self._etag = client.put_object(Bucket=bucket, Key=key, Body=body, IfNoneMatch="*")["ETag"]
                return
            except Exception as exc:  # noqa: BLE001 -- botocore's ClientError
                if s3_error_code(exc) not in _CONFLICT:
                    raise
            try:
                got = client.get_object(Bucket=bucket, Key=key)
            except Exception as exc:  # noqa: BLE001
                if s3_error_code(exc) in ("NoSuchKey", "404"):
                    continue  # released between our create and our read: create again
                raise
            try:
                other = json.loads(got["Body"].read() or b"{}")
            except ValueError:
                other = {}
            now = parsedate_to_datetime(got["ResponseMetadata"]["HTTPHeaders"]["date"])
            age = (now - got["LastModified"]).total_seconds()
            if age <= float(other.get("ttl", self.ttl)):
                raise self._refuse(other, age)
            try:  # lapsed: take it over, if no other build did first
                self._etag = client.put_object(Bucket=bucket, Key=key, Body=body, IfMatch=got["ETag"])["ETag"]
                return
            except Exception as exc:  # noqa: BLE001
                if s3_error_code(exc) in _CONFLICT:
                    raise self._refuse(other, None) from None
                if s3_error_code(exc) in ("NoSuchKey", "404"):
                    continue
                raise
        raise BuildLocked(f"could not claim {self.location}")

    def _beat_s3(self) -> bool:
        bucket, key = bucket_key(self.path)
        try:
            self._etag = s3_client(self.fs).put_object(Bucket=bucket, Key=key, Body=json.dumps(self._claim).encode(),
                                                       IfMatch=self._etag)["ETag"]
            return True
        except Exception as exc:  # noqa: BLE001
            if s3_error_code(exc) in _CONFLICT + ("NoSuchKey", "404"):
                return False
            raise


def check_lease(location) -> None:
    """Raise :class:`LeaseUnsupported` when the store of ``location`` offers no exclusive create
    this code uses for a lease (anything but a local disk or S3)."""
    fs, _ = resolve(location)
    if not (is_local(fs) or is_s3(fs)):
        raise LeaseUnsupported(f"{location}: this store ({fs.type_name}) offers no exclusive create that "
                               "light-hoi uses for its build lease; if no other build writes there, run with --no-lease")


def _read_json(path: str) -> dict:
    try:
        with open(path) as fh:
            return json.loads(fh.read() or "{}")
    except (OSError, json.JSONDecodeError):
        return {}


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this machine runs (a process of another user's counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

