"""The order the suite's files go to xdist's workers (tests/conftest.py, ``file_order``): the
longest file first, and the file its worker holds behind it a quick one."""

from conftest import file_order


def test_the_longest_file_goes_first_with_a_quick_one_behind_it():
    counts = {"a.py": 1, "b.py": 38, "c.py": 20, "d.py": 2, "e.py": 5, "f.py": 1}
    # a: the longest (marked first); b, f: have slow tests; d: the fewest tests of the quick files
    order = file_order(counts, first={"a.py"}, slow={"b.py", "f.py"}, workers=2)
    assert order == ["a.py", "b.py", "d.py", "c.py", "e.py", "f.py"]
    assert file_order(counts, first=set(), slow=set(), workers=2) == ["b.py", "c.py", "e.py", "d.py", "a.py", "f.py"]
    # one process (no xdist): the longest first, then a quick one, then the rest
    assert file_order(counts, first={"a.py"}, slow={"b.py", "f.py"}, workers=1) == ["a.py", "d.py", "b.py", "c.py", "e.py", "f.py"]
