"""Versioned Arrow schemas of the two dataset tables (DESIGN §4).

Every change to a schema in this module must bump :data:`FORMAT_VERSION` and list the fields it
added in :data:`ADDED_FIELDS`; the golden snapshot test (``tests/schemas/test_golden.py``) fails
otherwise. Changes are additive, so a dataset of an older version is read by :func:`upgrade`
(the fields it lacks read as null) and checked against :func:`schema_for` its version.

Per-frame arrays are stored one row per sequence, as ``list<fixed_size_list<float32, D>>``: a
(T, D) array per row with T free and D fixed by the schema.
"""

from __future__ import annotations

import hashlib

import pyarrow as pa

FORMAT_VERSION = 6

NUM_JOINTS = 52
JOINT_DIMS = NUM_JOINTS * 3  # 156
HAND_ROT_DIMS = 30
BODY_POSE_DIMS = NUM_JOINTS * 3  # SMPL-H axis-angle poses, 156
ROT6D_DIMS = 6
TRANS_DIMS = 3
FOOT_CONTACT_JOINTS = 4  # left ankle, left foot, right ankle, right foot (FACTS §1)
BPS_POINTS = 1024
BPS_DIMS = 2 * BPS_POINTS * 3 + 1  # 6145, FACTS §3
SURFACE_PARAM_DIMS = 4  # part index, then the point's coordinates in the part's frame in [-1, 1]^3

SEQUENCE_KINDS = ("source", "augmented", "generated")  # provenance.kind
SPLITS = ("train", "val", "test")



def _list(value: pa.DataType, size: int = -1) -> pa.DataType:
    """A list type whose child is named ``element``, as Parquet's compliant nested types store it,
    so that a schema read back from a file equals the one written."""
    return pa.list_(pa.field("element", value), size)


def _frames(width: int, value: pa.DataType = pa.float32()) -> pa.DataType:
    """(T, width) per row."""
    return _list(_list(value, width))


QUALITY_METRICS = (
    "penetration",
    "penetration_body",
    "floating",
    "ch_prec",
    "ch_rec",
    "ch_f1",
    "contact_distance_error",
    "bone_length_error",
    "jitter",
    "foot_skating",
    # resolution-independent body-object collision (v4): the integral of penetration depth over
    # the object's surface inside the body (m^3, about the overlap volume), mean over frames, and
    # the deepest point (m), both from a fixed number of area-weighted surface samples
    "body_penetration",
    "body_penetration_max",
    # of the frames where the object rests on the ground unheld, the fraction in no stable pose
    # (and, with quality.rest_pose: as_source, in another resting pose than the source's) (v4;
    # null: it never rests unheld)
    "implausible_rest",
    # augmented rows: of those frames, the fraction in another stable pose than the one the
    # source's carries over to, and not one alike (v5; null: never at rest, or no source pose)
    "rest_pose_changed",
)

PROVENANCE_TYPE = pa.struct(
    [
        pa.field("kind", pa.string(), nullable=False),
        pa.field("source_object_id", pa.string()),
        pa.field("target_object_id", pa.string()),
        pa.field("correspondence_model_id", pa.string()),
        pa.field("recipe_hash", pa.string()),
        pa.field("code_version", pa.string()),
        # generated rows: JSON of the checkpoint (path, sha256, step), the sampler settings and the seed
        pa.field("generation", pa.string()),
    ]
)

QUALITY_TYPE = pa.struct(
    [pa.field(name, pa.float32()) for name in QUALITY_METRICS]
    + [
        pa.field("accepted", pa.bool_(), nullable=False),
        pa.field("reject_reason", pa.string()),
    ]
)


def _metadata(table: str) -> dict[bytes, bytes]:
    return {
        b"light_hoi.table": table.encode(),
        b"light_hoi.format_version": str(FORMAT_VERSION).encode(),
    }


SEQUENCE_SCHEMA = pa.schema(
    [
        pa.field("sequence_id", pa.string(), nullable=False),
        pa.field("source_sequence_id", pa.string(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("texts", _list(pa.string()), nullable=False),
        pa.field("fps", pa.float32(), nullable=False),
        pa.field("num_frames", pa.int32(), nullable=False),
        pa.field("betas", _list(pa.float32())),
        pa.field("gender", pa.string()),
        # SMPL-H parameters of the body (v6) when the row has them (read from SMPL-H data without
        # conversion, or fitted to the joints): axis-angle poses (T, 156: global orientation, 21 body,
        # 15 + 15 hand joints, absolute) and translations (T, 3), with ``betas`` and ``gender``;
        # null for a row of joints only
        pa.field("body_poses", _frames(BODY_POSE_DIMS)),
        pa.field("body_trans", _frames(TRANS_DIMS)),
        pa.field("joints", _frames(JOINT_DIMS), nullable=False),
        pa.field("hand_rot", _frames(HAND_ROT_DIMS), nullable=False),
        pa.field("obj_rot6d", _frames(ROT6D_DIMS), nullable=False),
        pa.field("obj_trans", _frames(TRANS_DIMS), nullable=False),
        pa.field("object_id", pa.string(), nullable=False),
        pa.field("object_category", pa.string(), nullable=False),
        pa.field("contacts", _frames(NUM_JOINTS, pa.bool_()), nullable=False),
        pa.field("foot_contacts", _frames(FOOT_CONTACT_JOINTS, pa.bool_()), nullable=False),
        pa.field("provenance", PROVENANCE_TYPE, nullable=False),
        pa.field("quality", QUALITY_TYPE, nullable=False),
    ],
    metadata=_metadata("sequences"),
)

OBJECT_SCHEMA = pa.schema(
    [
        pa.field("object_id", pa.string(), nullable=False),
        pa.field("name", pa.string(), nullable=False),
        pa.field("category", pa.string(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
        pa.field("licence", pa.string(), nullable=False),
        # Mesh in the object's own frame, metres, y up (world = R p + t).
        pa.field("vertices", _frames(3), nullable=False),
        pa.field("faces", _frames(3, pa.int32()), nullable=False),
        # The watertight, manifold surface the signed distances, surface samples and BPS come
        # from when it is not the mesh itself (a repaired scan, within the repair's tolerance of
        # it); null when the mesh is watertight as it is.
        pa.field("solid_vertices", _frames(3)),
        pa.field("solid_faces", _frames(3, pa.int32())),
        # Area-uniform surface samples in the mesh frame, outward unit normals, and (synthetic
        # objects only) their parametric coordinate: part index, then [-1, 1]^3 in the part frame.
        pa.field("surface_points", _frames(3), nullable=False),
        pa.field("surface_normals", _frames(3), nullable=False),
        pa.field("surface_params", _frames(SURFACE_PARAM_DIMS)),
        # Normalisation of FACTS §3: p_norm = (p - norm_center) * norm_scale, AABB diagonal 1.
        pa.field("norm_center", _list(pa.float32(), 3), nullable=False),
        pa.field("norm_scale", pa.float32(), nullable=False),
        # Signed distance (metres, negative inside) on a regular grid spanning [sdf_min, sdf_max]
        # of the mesh frame, C order (x, y, z), sdf_resolution^3 values.
        pa.field("sdf_resolution", pa.int32(), nullable=False),
        pa.field("sdf_min", _list(pa.float32(), 3), nullable=False),
        pa.field("sdf_max", _list(pa.float32(), 3), nullable=False),
        pa.field("sdf_grid", _list(pa.float32()), nullable=False),
        # LIGHT geometry vector (FACTS §3): raw BPS deltas, normalised BPS deltas, scale.
        pa.field("bps", _list(pa.float32(), BPS_DIMS), nullable=False),
        # Generator parameters (JSON) of a synthetic object; null for read meshes.
        pa.field("shape_params", pa.string()),
    ],
    metadata=_metadata("objects"),
)

TABLES = {"sequences": SEQUENCE_SCHEMA, "objects": OBJECT_SCHEMA}

# version -> the fields it added, as (table, top-level field) or (table, struct field, child)
ADDED_FIELDS: dict[int, tuple[tuple[str, ...], ...]] = {
    2: (("sequences", "quality", "penetration_body"),),
    3: (("sequences", "provenance", "generation"),),
    4: (("sequences", "quality", "body_penetration"), ("sequences", "quality", "body_penetration_max"),
        ("sequences", "quality", "implausible_rest"),
        ("objects", "solid_vertices"), ("objects", "solid_faces")),
    5: (("sequences", "quality", "rest_pose_changed"),),
    6: (("sequences", "body_poses"), ("sequences", "body_trans")),
}


def schema_for(table: str, version: int) -> pa.Schema:
    """The schema ``table`` had in format ``version`` (1 to :data:`FORMAT_VERSION`): the current
    one without the fields added after it."""
    if table not in TABLES:
        raise ValueError(f"table: expected one of {sorted(TABLES)}, got {table!r}")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise ValueError(f"version: expected 1 to {FORMAT_VERSION}, got {version!r}")
    schema = TABLES[table]
    for v in range(version + 1, FORMAT_VERSION + 1):
        for added in ADDED_FIELDS.get(v, ()):
            if added[0] != table:
                continue
            i = schema.get_field_index(added[1])
            if len(added) == 2:
                schema = schema.remove(i)
            else:
                f = schema.field(i)
                children = [c for c in f.type if c.name != added[2]]
                schema = schema.set(i, f.with_type(pa.struct(children)))
    meta = dict(schema.metadata)
    meta[b"light_hoi.format_version"] = str(version).encode()
    return schema.with_metadata(meta)


def columns_added_since(table: str, version: int | None) -> set[str]:
    """The top-level columns of ``table`` that versions after ``version`` added (a file of that
    version lacks them); every one when ``version`` is None."""
    first = 1 if version is None else version + 1
    return {a[1] for v in range(first, FORMAT_VERSION + 1) for a in ADDED_FIELDS.get(v, ())
            if a[0] == table and len(a) == 2}


def file_version(schema: pa.Schema) -> int | None:
    """The format version a file's schema metadata records (None when it records none)."""
    raw = (schema.metadata or {}).get(b"light_hoi.format_version")
    try:
        return int(raw) if raw is not None else None
    except ValueError:
        return None


def _upgrade_column(column, field: pa.Field):
    """A column (Array or ChunkedArray) of an older version in the current ``field``'s type: struct
    children added since read as null."""
    if column.type.equals(field.type):
        return column
    if isinstance(column, pa.ChunkedArray):
        return pa.chunked_array([_upgrade_column(c, field) for c in column.chunks], field.type)
    if not pa.types.is_struct(field.type) or not pa.types.is_struct(column.type):
        raise ValueError(f"{field.name}: stored as {column.type}, this code reads {field.type}")
    have = {column.type.field(i).name: i for i in range(column.type.num_fields)}
    children = [column.field(have[c.name]) if c.name in have else pa.nulls(len(column), c.type)
                for c in field.type]
    return pa.StructArray.from_arrays(children, fields=list(field.type), mask=column.is_null())


def upgrade(table: str, data, requested: list[str] | None = None):
    """``data`` (a pa.Table or pa.RecordBatch read from a ``table`` file of any version) in this
    code's schema: fields added since its version read as null. ``requested``: the columns the
    caller asked for (None: all); an added column among them that the file lacks is added as null.
    Data of the current version is returned as it is."""
    version = file_version(data.schema)
    if version == FORMAT_VERSION:
        return data
    current = TABLES[table]
    names, columns = [], []
    for f in current:
        if f.name in data.schema.names:
            columns.append(_upgrade_column(data.column(f.name), f))
        elif (requested is None or f.name in requested) and version is not None \
                and f.name in columns_added_since(table, version):
            columns.append(pa.nulls(data.num_rows, f.type))
        else:
            continue
        names.append(f.name)
    schema = pa.schema([current.field(n) for n in names], metadata=current.metadata)
    if isinstance(data, pa.RecordBatch):
        return pa.RecordBatch.from_arrays(columns, schema=schema)
    return pa.Table.from_arrays(columns, schema=schema)


def schema_text(schema: pa.Schema) -> str:
    """Canonical text of a schema, including field nullability and metadata."""
    return schema.to_string(show_field_metadata=True, show_schema_metadata=True)


def schema_hash(schema: pa.Schema) -> str:
    """sha256 hex digest of :func:`schema_text`."""
    return hashlib.sha256(schema_text(schema).encode()).hexdigest()
