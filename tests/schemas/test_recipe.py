import pytest
import yaml

from schemas.errors import RecipeError
from schemas.recipe import Recipe

CATS = ("box", "chair", "table", "stool", "bottle", "mug")


def base():
    return {
        "name": "r", "output": "out",
        "objects": [{"kind": "synthetic", "instances_per_category": 2}],
        "sources": [{"kind": "synthetic", "num_sequences": 3}],
    }


def load(tmp_path, raw):
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump(raw))
    return Recipe.load(p, CATS)


def test_valid_recipe_and_defaults(tmp_path):
    r = load(tmp_path, base())
    assert r.output == (tmp_path / "out").resolve()
    assert r.split.by == "sequence" and r.shards.target_bytes == 128 * 1024 * 1024
    assert len(r.content_hash()) == 64
    # the output location does not change what is built
    assert r.with_output(tmp_path / "elsewhere").content_hash() == r.content_hash()


def test_demo_recipe_is_valid():
    from pathlib import Path

    r = Recipe.load(Path(__file__).parents[2] / "data_manifests" / "demo.yaml", CATS)
    assert r.sources[0].num_sequences >= 100


@pytest.mark.parametrize("change, field", [
    (lambda r: r.update(colour="red"), "colour"),
    (lambda r: r["sources"][0].update(num_sequences=-1), "sources[0].num_sequences"),
    (lambda r: r["sources"].append({"kind": "joints_npz", "path": "/no/such/dir"}), "sources[1].path"),
    (lambda r: r["sources"].append({"kind": "omomo", "path": "."}), "sources[1].mesh_dir"),
    (lambda r: r["sources"].append({"kind": "bvh", "path": "."}), "sources[1].kind"),
    (lambda r: r["objects"][0].update(categories=["spaceship"]), "objects[0].categories[0]"),
    (lambda r: r.update(quality={"min_ch_f1": 1.5}), "quality.min_ch_f1"),
    (lambda r: r.update(quality={"max_penetration": -0.1}), "quality.max_penetration"),
    (lambda r: r.update(targets_per_sequence=-2), "targets_per_sequence"),
    (lambda r: r.update(split={"by": "sequence", "test_fraction": 0.7, "val_fraction": 0.4}), "split.test_fraction"),
    (lambda r: r.update(split={"by": "person"}), "split.by"),
    (lambda r: r.update(objects=[]), "sources[0]"),
    (lambda r: r.pop("output"), "output"),
    (lambda r: r.update(shards={"target_bytes": 10}), "shards.target_bytes"),
    (lambda r: r.update(size_ratio={"box": [2.0, 3.0]}), "size_ratio.box[0]"),
    (lambda r: r.update(size_ratio={"box": 1.5}), "size_ratio.box"),
    (lambda r: r["objects"].append({"kind": "mesh_folder", "path": ".", "up_axis": "x"}), "objects[1].up_axis"),
])
def test_bad_recipe_names_the_field(tmp_path, change, field):
    raw = base()
    change(raw)
    with pytest.raises(RecipeError) as err:
        load(tmp_path, raw)
    assert err.value.field == field, str(err.value)
    assert field in str(err.value)


def test_not_yaml(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("name: [unclosed")
    with pytest.raises(RecipeError, match="not valid YAML"):
        Recipe.load(p, CATS)


def test_source_up_axis(tmp_path):
    raw = base()
    raw["sources"] += [{"kind": "interact", "path": "."}, {"kind": "omomo", "path": ".", "mesh_dir": "."},
                       {"kind": "joints_npz", "path": "."}, {"kind": "omomo", "path": ".", "mesh_dir": ".", "up_axis": "auto"}]
    r = load(tmp_path, raw)
    assert [s.up_axis for s in r.sources] == [None, "y", "z", None, "auto"]  # joints_npz: each file's own
    assert [s.get("up_axis") for s in r.content()["sources"]] == [None, "y", "z", None, "auto"]  # None: left out
    raw["sources"][1]["up_axis"] = "y"  # the default, said: the same build
    assert load(tmp_path, raw).content_hash() == r.content_hash()
    raw["sources"][1]["up_axis"] = "z"
    assert load(tmp_path, raw).content_hash() != r.content_hash()
    for i, src, message in ((1, {"up_axis": "x"}, "must be one of"), (0, {"up_axis": "y"}, "synthetic source takes no up_axis"),
                            (3, {"up_axis": True}, "must be one of")):
        bad = base()
        bad["sources"] = [dict(s) for s in raw["sources"]]
        bad["sources"][i].update(src)
        with pytest.raises(RecipeError, match=message) as err:
            load(tmp_path, bad)
        assert err.value.field == f"sources[{i}].up_axis"


def test_size_ratio_and_library_up_axis(tmp_path):
    r = load(tmp_path, base())
    assert r.size_range("box") == (0.5, 2.0) and "size_ratio" not in r.content()  # the default: left out
    raw = dict(base(), size_ratio={"box": [0.8, 1.25]})
    s = load(tmp_path, raw)
    assert s.size_range("box") == (0.8, 1.25) and s.size_range("chair") == (0.5, 2.0)
    assert s.content_hash() != r.content_hash()
    lib = {"kind": "mesh_folder", "path": "."}
    plain = load(tmp_path, dict(base(), objects=base()["objects"] + [lib]))
    zup = load(tmp_path, dict(base(), objects=base()["objects"] + [dict(lib, up_axis="z")]))
    assert plain.objects[1].up_axis is None and zup.objects[1].up_axis == "z"
    assert plain.content_hash() != zup.content_hash()
    said = load(tmp_path, dict(base(), objects=base()["objects"] + [dict(lib, up_axis="y")]))
    assert said.objects[1].up_axis == "y"
