"""Split assignment: held-out objects named by id, name or whole category (DESIGN §5)."""

from pipeline.splits import held_out_objects, sequence_split
from schemas.recipe import SplitSpec

OBJECTS = {"o1": ("box_000", "box"), "o2": ("box_001", "box"), "o3": ("mug_000", "mug"), "o4": ("mug_001", "mug"),
           "o5": ("chair_000", "chair")}


def test_by_object_holds_out_named_objects_and_whole_categories():
    spec = SplitSpec(by="object", held_out=("box_000", "mug", "o5"))
    held = held_out_objects(spec, OBJECTS, 0)
    assert held == {"o1", "o3", "o4", "o5"}
    assert sequence_split(spec, "s1", "o3", held, 0) == "test"
    assert sequence_split(spec, "s2", "o2", held, 0) == "train"


def test_by_category_and_by_sequence():
    assert held_out_objects(SplitSpec(by="category", held_out=("mug",)), OBJECTS, 0) == {"o3", "o4"}
    assert held_out_objects(SplitSpec(by="sequence"), OBJECTS, 0) == set()
    drawn = held_out_objects(SplitSpec(by="object", test_fraction=0.5), OBJECTS, 0)
    assert drawn == held_out_objects(SplitSpec(by="object", test_fraction=0.5), OBJECTS, 0)  # deterministic
