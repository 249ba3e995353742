"""File-system access for datasets: local paths or any ``pyarrow.fs`` URI (s3://, gs://, ...), and
how each kind of store writes a file whole.

Locations. A plain path (or ``file://``) is local. ``s3://bucket/prefix?endpoint_override=host:port&
scheme=http&region=r`` is parsed here (the three query keys, nothing else) into an
``S3FileSystem`` with bounded timeouts and retries, so a wrong endpoint fails in seconds; without
``endpoint_override`` the standard ``AWS_ENDPOINT_URL_S3`` / ``AWS_ENDPOINT_URL`` variables apply,
and credentials come from the AWS SDK's usual chain (``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``
/ ``AWS_SESSION_TOKEN``, ``AWS_PROFILE``, instance roles). Other schemes go to
``pyarrow.fs.FileSystem.from_uri``.

Writing a file whole (:func:`atomic_write`, :func:`put_file`): on a local disk through a temporary
sibling renamed over the name; on S3 one ``PutObject`` through boto3 (atomic per object, with a
SHA-256 checksum the store keeps), never a multipart stream that a failure could complete with
part of the bytes; on other stores a temporary object moved over the name (a server-side copy
there: the name shows the old object or the whole new one). Readers never see part of a file.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import os
import shutil
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import BinaryIO
from urllib.parse import parse_qs, urlsplit

import pyarrow as pa
import pyarrow.fs as pafs

from schemas.errors import ContractError

S3_QUERY = ("endpoint_override", "scheme", "region")
S3_MAX_PUT = 5 * 1024**3  # one PutObject holds at most 5 GiB
CONNECT_TIMEOUT = 5.0  # seconds: an endpoint that does not answer fails fast
REQUEST_TIMEOUT = 60.0
ATTEMPTS = 3


class StoreError(ContractError):
    """A dataset location that cannot be used: an unknown scheme, a bad query, an unreachable
    endpoint, a missing bucket, refused credentials. ``field`` is the location as given."""


def resolve(location: str | os.PathLike) -> tuple[pafs.FileSystem, str]:
    """(file system, root path inside it) of a dataset location. Plain paths are local."""
    loc = str(location)
    if "://" not in loc:
        return pafs.LocalFileSystem(), str(Path(loc).resolve())
    scheme = loc.split("://", 1)[0].lower()
    if scheme == "file":
        return pafs.LocalFileSystem(), str(Path(urlsplit(loc).path).resolve())
    if scheme == "s3":
        return _s3(loc)
    try:
        return pafs.FileSystem.from_uri(loc)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OSError, ValueError) as exc:
        raise StoreError(loc, f"not a location this code can open ({str(exc).splitlines()[0]})") from None


def is_uri(location: str | os.PathLike) -> bool:
    """Whether ``location`` names a store rather than a local path (``file://`` is local)."""
    loc = str(location)
    return "://" in loc and not loc.lower().startswith("file://")


def is_local(fs: pafs.FileSystem) -> bool:
    return isinstance(fs, pafs.LocalFileSystem)


def is_s3(fs: pafs.FileSystem) -> bool:
    return isinstance(fs, pafs.S3FileSystem)


def _s3(loc: str) -> tuple[pafs.FileSystem, str]:
    parts = urlsplit(loc)
    if not parts.netloc:
        raise StoreError(loc, "an s3:// location names a bucket: s3://BUCKET/PREFIX")
    query = {}
    for key, values in parse_qs(parts.query, keep_blank_values=True).items():
        if key not in S3_QUERY:
            raise StoreError(loc, f"unknown query key {key!r} (an s3 location takes {', '.join(S3_QUERY)})")
        query[key] = values[-1]
    endpoint, scheme = query.get("endpoint_override"), query.get("scheme")
    if endpoint is None:
        env = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        if env:
            e = urlsplit(env if "://" in env else f"https://{env}")
            endpoint, scheme = e.netloc, scheme or e.scheme
    if scheme not in (None, "http", "https"):
        raise StoreError(loc, f"scheme: expected http or https, got {scheme!r}")
    region = query.get("region") or os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if region is None and endpoint is not None:
        region = "us-east-1"  # a store at an endpoint of its own: the region is a label
    root = f"{parts.netloc}/{parts.path.strip('/')}".rstrip("/")
    return _s3_filesystem(endpoint, scheme or "https", region, parts.netloc, os.getpid()), root


@functools.lru_cache(maxsize=32)
def _s3_filesystem(endpoint: str | None, scheme: str, region: str | None, bucket: str, pid: int) -> pafs.S3FileSystem:
    """(cached per process: a forked child, such as a DataLoader worker, makes its own clients)"""
    if region is None:  # AWS itself: the bucket's own region (one request)
        try:
            region = pafs.resolve_s3_region(bucket)
        except (OSError, ValueError) as exc:
            raise StoreError(f"s3://{bucket}", f"cannot find the bucket's region ({str(exc).splitlines()[0]})") from None
    return pafs.S3FileSystem(endpoint_override=endpoint, scheme=scheme, region=region,
                             connect_timeout=CONNECT_TIMEOUT, request_timeout=REQUEST_TIMEOUT,
                             retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=ATTEMPTS))


def s3_client(fs: pafs.S3FileSystem):
    """A boto3 S3 client for the same endpoint, region and credentials as ``fs`` (cached)."""
    kw = fs.__reduce__()[1][0]  # the file system's own constructor arguments
    return _client(kw.get("endpoint_override") or None, kw.get("scheme") or "https", kw.get("region") or None,
                   kw.get("access_key"), kw.get("secret_key"), kw.get("session_token"), os.getpid())


@functools.lru_cache(maxsize=32)
def _client(endpoint, scheme, region, access_key, secret_key, session_token, pid):
    import boto3
    from botocore.config import Config

    url = None if endpoint is None else (endpoint if "://" in endpoint else f"{scheme}://{endpoint}")
    return boto3.session.Session().client(
        "s3", endpoint_url=url, region_name=region, aws_access_key_id=access_key or None,
        aws_secret_access_key=secret_key or None, aws_session_token=session_token or None,
        config=Config(connect_timeout=CONNECT_TIMEOUT, read_timeout=REQUEST_TIMEOUT,
                      retries={"max_attempts": ATTEMPTS, "mode": "standard"}))


def bucket_key(path: str) -> tuple[str, str]:
    """``bucket/key/...`` -> (bucket, key)."""
    bucket, _, key = path.partition("/")
    return bucket, key


def s3_error_code(exc: BaseException) -> str | None:
    """The S3 error code of a botocore ClientError (None for another exception)."""
    response = getattr(exc, "response", None)
    return response.get("Error", {}).get("Code") if isinstance(response, dict) else None


def join(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts])


def exists(fs: pafs.FileSystem, path: str) -> bool:
    return fs.get_file_info(path).type != pafs.FileType.NotFound


def is_file(fs: pafs.FileSystem, path: str) -> bool:
    return fs.get_file_info(path).type == pafs.FileType.File


def read_bytes(fs: pafs.FileSystem, path: str) -> bytes:
    with fs.open_input_stream(path) as f:
        return f.read()


def list_files(fs: pafs.FileSystem, folder: str) -> dict[str, int]:
    """Base name -> size of the files directly in ``folder`` (one listing; {} when it is absent)."""
    try:
        infos = fs.get_file_info(pafs.FileSelector(folder, recursive=False, allow_not_found=True))
    except FileNotFoundError:
        return {}
    return {i.base_name: i.size for i in infos if i.type == pafs.FileType.File}


def make_dirs(fs: pafs.FileSystem, folder: str) -> None:
    """Create ``folder`` (and its parents) on a local disk; a store has no folders (a marker
    object would be listed as a file of the dataset), so nothing is made there."""
    if is_local(fs):
        fs.create_dir(folder, recursive=True)


def delete_tree(fs: pafs.FileSystem, folder: str) -> None:
    """Remove ``folder`` and everything under it (nothing when it is absent). On S3 the objects
    are deleted by prefix (pyarrow's own delete leaves a folder marker object behind); OSError
    naming the first object the store would not delete."""
    if is_local(fs):
        shutil.rmtree(folder, ignore_errors=True)
    elif is_s3(fs):
        bucket, key = bucket_key(folder)
        client = s3_client(fs)
        try:
            for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=key.rstrip("/") + "/"):
                keys = [{"Key": o["Key"]} for o in page.get("Contents", [])]
                if keys:
                    errors = client.delete_objects(Bucket=bucket, Delete={"Objects": keys, "Quiet": True}).get("Errors")
                    if errors:
                        e = errors[0]
                        raise OSError(f"s3://{bucket}/{e.get('Key')}: deleting refused ({e.get('Code')}: "
                                      f"{e.get('Message', '')}; {len(errors)} objects left)")
        except OSError:
            raise
        except Exception as exc:  # noqa: BLE001 -- botocore's errors: one line naming the folder
            raise s3_os_error(exc, "deleting", folder) from None
    elif fs.get_file_info(folder).type == pafs.FileType.Directory:
        fs.delete_dir(folder)


def delete_file(fs: pafs.FileSystem, path: str) -> bool:
    """Remove one file; False when it was not there."""
    if is_s3(fs):  # (pyarrow's own delete of a folder's last file leaves a marker object behind)
        if not is_file(fs, path):
            return False
        bucket, key = bucket_key(path)
        try:
            s3_client(fs).delete_object(Bucket=bucket, Key=key)
        except Exception as exc:  # noqa: BLE001
            raise s3_os_error(exc, "deleting", path) from None
        return True
    try:
        fs.delete_file(path)
        return True
    except FileNotFoundError:
        return False


def move_file(fs: pafs.FileSystem, src: str, dst: str) -> None:
    """Move one file over ``dst`` (a rename locally; a copy and a delete on a store)."""
    if is_s3(fs):
        sb, sk = bucket_key(src)
        db, dk = bucket_key(dst)
        try:
            s3_client(fs).copy_object(Bucket=db, Key=dk, CopySource={"Bucket": sb, "Key": sk})
        except Exception as exc:  # noqa: BLE001
            raise s3_os_error(exc, "copying", src) from None
        delete_file(fs, src)
        return
    if is_file(fs, dst) and not is_local(fs):
        fs.delete_file(dst)  # not every file system's move replaces
    fs.move(src, dst)


def sha256(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


def _b64(hex_digest: str) -> str:
    return base64.b64encode(bytes.fromhex(hex_digest)).decode()


def atomic_write(fs: pafs.FileSystem, path: str, data) -> None:
    """Write ``data`` (bytes) to ``path`` whole: readers see the old file or the new one, never a
    partial one (module docstring: how each kind of store does it)."""
    import io

    data = bytes(data)
    put_file(fs, path, io.BytesIO(data), len(data), sha256(data))


def write_file(location: str | os.PathLike, data) -> None:
    """``data`` (bytes) written whole as the file or store object ``location`` (a path or a URI),
    through :func:`atomic_write`: readers see the old file or the new one, never a partial one."""
    fs, path = resolve(location)
    atomic_write(fs, path, data)


def put_file(fs: pafs.FileSystem, path: str, f: BinaryIO, size: int, digest: str) -> None:
    """Store the ``size`` bytes of file object ``f`` (from its current position; sha256
    ``digest``) as ``path`` in one write: an S3 ``PutObject`` with the digest as its checksum, or
    a local temporary renamed over the name."""
    if is_local(fs):
        parent, name = path.rsplit("/", 1)
        os.makedirs(parent, exist_ok=True)
        tmp = f"{parent}/.tmp-{uuid.uuid4().hex}-{name}"
        try:
            with open(tmp, "wb") as out:
                shutil.copyfileobj(f, out, 1 << 20)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return
    if is_s3(fs):
        if size > S3_MAX_PUT:
            raise OSError(f"{path}: {size} bytes is more than one S3 PutObject holds (5 GiB): "
                          "lower shards.target_bytes")
        bucket, key = bucket_key(path)
        try:
            s3_client(fs).put_object(Bucket=bucket, Key=key, Body=f, ContentLength=size,
                                     ChecksumAlgorithm="SHA256", ChecksumSHA256=_b64(digest))
        except Exception as exc:  # noqa: BLE001 -- botocore's errors: one line naming the object
            raise s3_os_error(exc, "writing", path) from None
        return
    # another store (GCS, Azure, ...): a temporary object, then a move over the name (a copy on
    # most stores: the name shows the old object or the whole new one); a failed write leaves at
    # most the temporary, which is deleted
    parent, name = path.rsplit("/", 1)
    tmp = f"{parent}/.tmp-{uuid.uuid4().hex}-{name}"
    try:
        with fs.open_output_stream(tmp) as out:
            shutil.copyfileobj(f, out, 1 << 20)
        fs.move(tmp, path)
    except BaseException:
        try:
            fs.delete_file(tmp)
        except OSError:
            pass
        raise


def s3_os_error(exc: BaseException, doing: str, path: str) -> OSError:
    """One line naming the object ``path`` and the store's answer to a botocore error."""
    code = s3_error_code(exc)
    what = f"{code}: {exc.response['Error'].get('Message', '')}".strip(": ") if code else str(exc).splitlines()[0]
    return OSError(f"s3://{path}: {doing} refused ({what})")


def verify_file(fs: pafs.FileSystem, path: str, size: int, digest: str, full: bool = False) -> str | None:
    """None when ``path`` holds ``size`` bytes with sha256 ``digest``, else what is wrong. The
    size is always checked; the content by the store's own checksum where it keeps one (S3), else
    (or with ``full``) by reading the file back."""
    info = fs.get_file_info(path)
    if info.type != pafs.FileType.File:
        return "missing"
    if info.size != size:
        return f"{info.size} bytes, {size} expected"
    if not full and is_local(fs):
        return None  # written here through a rename of a file whose digest was taken: the size tells
    if not full and is_s3(fs):
        bucket, key = bucket_key(path)
        try:
            head = s3_client(fs).head_object(Bucket=bucket, Key=key, ChecksumMode="ENABLED")
        except Exception as exc:  # noqa: BLE001
            raise s3_os_error(exc, "reading", path) from None
        stored = head.get("ChecksumSHA256")
        if stored is not None and "-" not in stored:
            return None if stored == _b64(digest) else "the store's sha256 differs"
    with fs.open_input_stream(path) as f:
        got = hashlib.sha256()
        while chunk := f.read(1 << 22):
            got.update(chunk)
    return None if got.hexdigest() == digest else "sha256 differs"


def verify_files(fs: pafs.FileSystem, root: str, entries, full: bool = False) -> list[str]:
    """Problems of the files ``entries`` (FileEntry-like: path, bytes, sha256) under ``root``, as
    ``path: problem`` lines (checked 16 at a time on a store)."""
    def one(e):
        problem = verify_file(fs, join(root, e.path), e.bytes, e.sha256, full)
        return None if problem is None else f"{e.path}: {problem}"

    entries = list(entries)
    if is_local(fs) or len(entries) < 2:
        found = [one(e) for e in entries]
    else:
        with ThreadPoolExecutor(16) as pool:
            found = list(pool.map(one, entries))
    return [p for p in found if p is not None]


def check_location(location: str | os.PathLike) -> None:
    """Raise StoreError when ``location``'s store cannot be used: an unreachable endpoint, a
    missing bucket, refused credentials. Local paths are left to the operations themselves."""
    loc = str(location)
    fs, root = resolve(loc)
    if is_local(fs):
        return
    if is_s3(fs):
        bucket, _ = bucket_key(root)
        try:
            s3_client(fs).head_bucket(Bucket=bucket)
        except Exception as exc:  # noqa: BLE001 -- botocore's errors, named below
            code = s3_error_code(exc)
            if type(exc).__name__ in ("NoCredentialsError", "PartialCredentialsError"):
                raise StoreError(loc, "no credentials for the store: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY "
                                      "(or AWS_PROFILE)") from None
            if code in ("404", "NoSuchBucket", "NotFound"):
                raise StoreError(loc, f"bucket {bucket!r} does not exist") from None
            if code in ("403", "AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch", "Forbidden"):
                raise StoreError(loc, f"access to bucket {bucket!r} refused (HTTP {code}): check the credentials "
                                      "(AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_PROFILE)") from None
            if code is not None:
                raise StoreError(loc, f"bucket {bucket!r}: the store answered {code}") from None
            raise StoreError(loc, f"store unreachable ({str(exc).splitlines()[0][:200]})") from None
        return
    try:
        fs.get_file_info(root)
    except OSError as exc:
        raise StoreError(loc, f"store unreachable ({str(exc).splitlines()[0][:200]})") from None
