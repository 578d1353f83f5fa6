"""Adversarial scenario files (issue 12, item 4): each bad file is one ScenarioFileError line naming the file
and the field, raised before anything is built with JAX; the tuning CLI turns it into exit status 2 and one
line on stderr, before any output folder exists."""

import copy
import gzip
import json
import os

import numpy as np
import pytest

from jneedle import scenario_file, scenarios, tuning

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "examples", "scenarios", "obstacle.json")
with open(EXAMPLE) as _handle:
    BASE_TEXT = _handle.read()
BASE = json.loads(BASE_TEXT)
_MARK = "__replace_me__"


def _lookup(data, keys):
    for key in keys:
        data = data[key]
    return data


def _keys(field):
    """``"obstacles[0].center[1]"`` -> ``["obstacles", 0, "center", 1]``."""
    keys = []
    for part in field.split("."):
        name, *indices = part.replace("]", "").split("[")
        keys += [name, *(int(i) for i in indices)]
    return keys


def _text(field=None, literal=None, data=None):
    """The example file as text, with the value at ``field`` replaced by the raw JSON ``literal``."""
    data = copy.deepcopy(BASE if data is None else data)
    if field is None:
        return json.dumps(data, indent=1)
    *parents, last = _keys(field)
    _lookup(data, parents)[last] = _MARK
    text = json.dumps(data, indent=1)
    assert text.count(f'"{_MARK}"') == 1
    return text.replace(f'"{_MARK}"', literal)


def _with(field, value, data=None):
    return _text(field, json.dumps(value), data)


@pytest.fixture
def no_jax_build(monkeypatch):
    """Fails the test if the reader builds anything with JAX (a path, a planning start, a Scenario check)."""

    def refuse(*args, **kwargs):
        raise AssertionError("a bad file reached the JAX-backed construction")

    monkeypatch.setattr(scenario_file, "_build_path", refuse)
    monkeypatch.setattr(tuning, "straight_bezier", refuse)
    monkeypatch.setattr(scenarios.Scenario, "check", refuse)


def _refused(tmp_path, content, *, name="bad.json"):
    """The one-line message of loading ``content`` (text or bytes) from a file in ``tmp_path``."""
    filename = tmp_path / name
    if isinstance(content, bytes):
        filename.write_bytes(content)
    else:
        filename.write_text(content, encoding="utf-8")
    with pytest.raises(scenario_file.ScenarioFileError) as error:
        scenario_file.load_scenario(filename)
    message = str(error.value)
    assert message.startswith(f"{scenario_file._clean(str(filename))}: "), message
    assert "\n" not in message and "\r" not in message and message.isprintable(), message
    assert len(message) < 600, message
    return message


# 1. Numbers that are not Python floats: 400+ digits (float() overflows), 4300+ digits (past Python's
#    int-string limit, a ValueError inside json), float literals past the float range; nesting too deep.

_BIG_NUMBERS = [
    ("num_steps", "1" + "0" * 400, "must be an integer in [1, 1e7]", "an integer of 401 digits"),
    ("needle.k1", "1" + "0" * 400, "must be a number in [1e-6, 1e6] (1/mm^2)", "an integer of 401 digits"),
    ("path.radius", "-" + "9" * 400, "must be a number in [1e-3, 1e6] (mm)", "an integer of 400 digits"),
    ("target[1]", "1" + "0" * 400, "must be a number in [-1e4, 1e4] (mm)", "an integer of 401 digits"),
    ("needle.kappa", "1" * 5000, "must be a number in [1e-6, 1] (1/mm)", "an integer of 5000 digits"),
    ("num_steps", "7" * 4301, "must be an integer in [1, 1e7]", "an integer of 4301 digits"),
    ("weights.margin", "1" * 100_000, "must be a number in [0, 100] (mm)", "an integer of 100000 digits"),
    ("obstacles[0].radius", "1e400", "must be finite", "1e400 (beyond the float range)"),
    ("uncertainty.offset_std", "-1.5e99999", "must be finite", "(beyond the float range)"),
    ("needle.dt", "0." + "0" * 5000 + "1", "must be in [1e-5, 1] (s)", "got 0.0"),
]


@pytest.mark.parametrize("field, literal, expected, shown", _BIG_NUMBERS,
                         ids=[f"{c[0]}-{len(c[1])}chars" for c in _BIG_NUMBERS])
def test_numbers_beyond_float_and_int_conversion_name_the_field(field, literal, expected, shown, tmp_path,
                                                                 no_jax_build):
    message = _refused(tmp_path, _text(field, literal))
    assert f"field `{field}`: {expected}" in message and shown in message, message


_DEEP = [
    ("arrays at the top", "[" * 5000 + "]" * 5000),
    ("objects at the top", '{"a": ' * 5000 + "1" + "}" * 5000),
    ("arrays in a field", _text("target", "[" * 5000 + "]" * 5000)),
    ("objects in a field", _text("needle", '{"kappa": ' * 5000 + "1" + "}" * 5000)),
    ("mixed, 100 000 deep", _text("weights", '[{"a": ' * 50_000 + "1" + "}]" * 50_000)),
]


@pytest.mark.parametrize("description, text", _DEEP, ids=[c[0] for c in _DEEP])
def test_nesting_too_deep_is_one_line_about_the_file(description, text, tmp_path, no_jax_build):
    assert "the file is nested too deeply to read" in _refused(tmp_path, text)


@pytest.mark.parametrize("field, expected", [("target", "`target`: must have shape (3,)"),
                                             ("path.start", "`path.start`: must have shape (3,)"),
                                             ("needle", "`needle`: must be a JSON object"),
                                             ("obstacles", "`obstacles[0]`: must be a JSON object")])
def test_moderate_nesting_where_a_value_belongs_names_the_field(field, expected, tmp_path, no_jax_build):
    message = _refused(tmp_path, _text(field, "[" * 200 + "]" * 200))
    assert expected in message and "[[[..." in message, message


# 2. Files that are not UTF-8 text.

_NOT_UTF8 = [
    ("latin-1", BASE_TEXT.replace('"obstacle"', '"t\u00e9l\u00e9"').encode("latin-1")),
    ("cp1252 quotes", BASE_TEXT.replace('"obstacle"', '"\u201cx\u201d"').encode("cp1252")),
    ("utf-16 with BOM", BASE_TEXT.encode("utf-16")),
    ("utf-16-le without BOM", BASE_TEXT.encode("utf-16-le")),
    ("utf-16-be without BOM", BASE_TEXT.encode("utf-16-be")),
    ("utf-32", BASE_TEXT.encode("utf-32")),
    ("gzip", gzip.compress(BASE_TEXT.encode(), mtime=0)),
    ("all bytes", bytes(range(256)) * 8),
    ("high bytes only", bytes(range(128, 256)) * 8),
    ("random", np.random.default_rng(12).integers(0, 256, 4096, dtype=np.uint8).tobytes()),
    ("NUL inside a string", BASE_TEXT.replace('"obstacle"', '"obst\x00acle"').encode()),
    ("overlong UTF-8 slash", b'{"name": "\xc0\xaf"}'),
    ("UTF-8 encoded surrogate", b'{"name": "\xed\xa0\x80"}'),
]


@pytest.mark.parametrize("description, content", _NOT_UTF8, ids=[c[0] for c in _NOT_UTF8])
def test_files_that_are_not_utf8_are_one_line(description, content, tmp_path, no_jax_build):
    message = _refused(tmp_path, content)
    assert ": the file is not UTF-8 JSON (" in message and message.endswith("save it as UTF-8"), message


def test_a_utf8_byte_order_mark_is_ignored(tmp_path):
    filename = tmp_path / "bom.json"
    filename.write_bytes(b"\xef\xbb\xbf" + BASE_TEXT.encode())
    assert scenario_file.load_scenario(filename).scenario.name == "obstacle"


# 3. Wrong JSON types anywhere a string, number, integer, array or object is expected (``"type": [1]`` was an
#    unhashable TypeError).

_EXPECTED = {
    "object": "must be a JSON object, got",
    "choice": "must be one of",
    "string": "must be a string, got",
    "number": "must be a number in",
    "integer": "must be an integer in [1, 1e7]",
    "vector": "must have shape (3,) (an array of 3 numbers), got",
    "obstacles": "must be a JSON array of obstacle objects, got",
}
_FIELDS = [
    ("needle", "object"), ("path", "object"), ("obstacles[0]", "object"), ("uncertainty", "object"),
    ("weights", "object"), ("path.type", "choice"), ("obstacles[0].type", "choice"), ("name", "string"),
    ("needle.kappa", "number"), ("needle.theta0", "number"), ("needle.v", "number"), ("path.radius", "number"),
    ("obstacles[0].radius", "number"), ("target_depth", "number"), ("uncertainty.offset_std", "number"),
    ("weights.margin", "number"), ("num_steps", "integer"), ("target", "vector"), ("path.start", "vector"),
    ("path.tangent", "vector"), ("obstacles[0].center", "vector"), ("obstacles", "obstacles"),
]
_WRONG = {"object": [[1], [], "x", 1, 1.5, True, None],
          "choice": [[1], {"a": 1}, 1, True, None, "Arc", ""],
          "string": [[1], {"a": 1}, 1, 1.5, True, False, None],
          "number": [[1], {"a": 1}, "1", "", True, False, None],
          "integer": [[1], {"a": 1}, "100", 100.0, 1e3, True, None],
          "vector": [{"a": 1}, "1,2,3", "abc", 1, True, None, [], [1, 2], [1, 2, 3, 4]],
          "obstacles": [{"type": "sphere"}, "x", 1, True, None]}
_TYPE_CASES = [(field, kind, value) for field, kind in _FIELDS for value in _WRONG[kind]]


@pytest.mark.parametrize("field, kind, value", _TYPE_CASES,
                         ids=[f"{f}={json.dumps(v)}" for f, _, v in _TYPE_CASES])
def test_wrong_json_types_name_the_field_and_what_was_expected(field, kind, value, tmp_path, no_jax_build):
    message = _refused(tmp_path, _with(field, value))
    assert f"field `{field}`: {_EXPECTED[kind]}" in message, message


@pytest.mark.parametrize("text, got", [("[1]", "an array [1]"), ('"x"', 'a string "x"'), ("1", "a number 1"),
                                       ("null", "null"), ("true", "a boolean true"),
                                       ("NaN", "NaN (not a JSON number)")])
def test_a_document_that_is_not_an_object(text, got, tmp_path, no_jax_build):
    assert _refused(tmp_path, text).endswith(f"bad.json: must be a JSON object, got {got}")


# 4. Names that would not be a safe folder name (runs/tune-<name>).

_BAD_NAMES = ["/../../escaped", "../x", "..", ".", ".hidden", "a/b", "a\\b", "C:x", "a\x00b", "a\nb", "tab\tx",
              "\x1b[31mred", "a\u2028b", "\ud800", "", " lead", "trail ", "a" * 65, "b" * 300, "t\u00e9l\u00e9",
              "\u540d\u524d", "a*b", "a?b", "a|b", "<x>", "a\"b"]


@pytest.mark.parametrize("name", _BAD_NAMES, ids=[ascii(n)[:30] for n in _BAD_NAMES])
def test_unsafe_names_are_refused(name, tmp_path, no_jax_build):
    message = _refused(tmp_path, _with("name", name))
    assert ("field `name`: must be 1 to 64 characters from A-Z a-z 0-9 . _ - and space, not starting with a "
            "dot or a space and not ending with a space (it names the output folder runs/tune-<name>), got ") \
        in message, message
    if len(name) > 64:
        assert message.endswith(f"({len(name)} characters)")


@pytest.mark.parametrize("name", ["obstacle", "my case", "case-1.2_b", "-x", "x.", "a" * 64, "_"])
def test_safe_names_are_kept(name, tmp_path):
    filename = tmp_path / "ok.json"
    filename.write_text(_with("name", name))
    assert scenario_file.load_scenario(filename).scenario.name == name


@pytest.mark.parametrize("stem, name", [("my_case", "my_case"), ("we ird(1)", "we ird_1_"), (".hidden", "hidden"),
                                        (" ", "scenario"), ("t\u00e9l\u00e9", "t_l_"), ("x" * 80, "x" * 64)])
def test_the_default_name_is_the_stem_made_safe(stem, name, tmp_path):
    data = copy.deepcopy(BASE)
    del data["name"]
    filename = tmp_path / f"{stem}.json"
    filename.write_text(json.dumps(data))
    assert scenario_file.load_scenario(filename).scenario.name == name


# 5. Numeric ranges: every number has one, refused with the field, the value and the range.

_RANGE_CASES = [
    ("num_steps", "1e12", "must be an integer in [1, 1e7] (a JSON integer such as 1000, not 1e3 or 1000.0), "
                          "got 1000000000000.0"),
    ("num_steps", "1000000000000", "must be an integer in [1, 1e7] (a JSON integer such as 1000, not 1e3 or "
                                   "1000.0), got 1000000000000"),
    ("num_steps", "10000001", "must be an integer in [1, 1e7]"),
    ("num_steps", "0", "must be an integer in [1, 1e7]"),
    ("num_steps", "-5", "must be an integer in [1, 1e7]"),
    ("num_steps", "21457.0", "must be an integer in [1, 1e7] (a JSON integer such as 1000, not 1e3 or 1000.0), "
                             "got 21457.0"),
    ("needle.dt", "1e-8", "must be in [1e-5, 1] (s), got 1e-08"),
    ("needle.dt", "2", "must be in [1e-5, 1] (s), got 2"),
    ("needle.kappa", "2.5", "must be in [1e-6, 1] (1/mm), got 2.5"),
    ("needle.kappa_hat", "-0.002", "must be in [1e-6, 1] (1/mm), got -0.002"),
    ("needle.theta0", "2", "must be in (0, pi/2) (rad), got 2 (theta = 0 is singular"),
    ("needle.k1", "1e7", "must be in [1e-6, 1e6] (1/mm^2), got 10000000.0"),
    ("needle.k2", "0", "must be in [1e-6, 1e6] (1/mm), got 0"),
    ("needle.phi0", "7", "must be in [-2 pi, 2 pi] (rad), got 7"),
    ("needle.v", "1e4", "must be in [1e-3, 1000] (mm/s), got 10000.0"),
    ("needle.v", "5e-324", "must be in [1e-3, 1000] (mm/s), got 5e-324"),
    ("needle.kappa", "1e-300", "must be in [1e-6, 1] (1/mm), got 1e-300"),
    ("needle.omega_max", "1e5", "must be in [1e-3, 1e4] (rad/s), got 100000.0"),
    ("path.radius", "1e7", "must be in [1e-3, 1e6] (mm), got 10000000.0"),
    ("path.length", "1e5", "must be in [1e-3, 1e4] (mm), got 100000.0"),
    ("path.start[0]", "-20000", "must be in [-1e4, 1e4] (mm), got -20000"),
    ("path.tangent[1]", "1e300", "must be in [-1e4, 1e4], got 1e+300"),
    ("path.bend", "[0, 1e-9, 0]", "must be a nonzero vector (norm >= 1e-6), got [0, 1e-09, 0]"),
    ("target[0]", "1e5", "must be in [-1e4, 1e4] (mm), got 100000.0"),
    ("target_depth", "1e5", "must be in [-1e4, 1e4] (mm), got 100000.0"),
    ("obstacles[0].radius", "1e5", "must be in [1e-3, 1e4] (mm), got 100000.0"),
    ("obstacles[0].center[2]", "1e5", "must be in [-1e4, 1e4] (mm), got 100000.0"),
    ("uncertainty.kappa_spread", "1", "must be in [0, 1) (relative), got 1"),
    ("uncertainty.offset_std", "1e3", "must be in [0, 100] (mm), got 1000.0"),
    ("uncertainty.heading_std", "2", "must be in [0, 1] (rad), got 2"),
    ("uncertainty.noise_std", "-1", "must be in [0, 100] (mm), got -1"),
    ("weights.tracking", "1e7", "must be in [0, 1e6], got 10000000.0"),
    ("weights.margin", "-1", "must be in [0, 100] (mm), got -1"),
    ("weights.softness", "0", "must be in [1e-6, 100] (mm), got 0"),
    ("weights.curvature_max", "5", "must be in [1e-6, 1] (1/mm), got 5"),
    ("weights.alignment_min", "2", "must be in [0, 1], got 2"),
    ("weights.reach_margin", "1", "must be in [0, 1) (relative), got 1"),
]


@pytest.mark.parametrize("field, literal, expected", _RANGE_CASES,
                         ids=[f"{c[0]}={c[1]}" for c in _RANGE_CASES])
def test_numbers_out_of_range_name_the_field_the_value_and_the_range(field, literal, expected, tmp_path,
                                                                      no_jax_build):
    message = _refused(tmp_path, _text(field, literal))
    assert f"field `{field}`: {expected}" in message, message


def _obstacles(count):
    return [{"type": "sphere", "center": [70.0, 50.0 + 10 * i, 0.0], "radius": 1.0} for i in range(count)]


_WORK_CASES = [
    ("given, 3 obstacles", {"num_steps": 9_000_000, "obstacles": _obstacles(3)},
     "field `num_steps`: 9000000 control periods x (1 + 3 obstacles) = 36000000 is more than 2e7"),
    ("given, 100 obstacles", {"num_steps": 200_000, "obstacles": _obstacles(100)},
     "field `num_steps`: 200000 control periods x (1 + 100 obstacles) = 20200000 is more than 2e7"),
    ("default, tiny dt", {"num_steps": None, "needle.dt": 1e-5},
     "field `num_steps`: the default (enough control periods of dt = 1e-05 s at v = 1 mm/s to reach "
     "target_depth = 140 mm, plus 10 %) is 21456488, more than 10000000"),
    ("default, 9 obstacles", {"num_steps": None, "needle.dt": 1e-4, "obstacles": _obstacles(9)},
     "field `num_steps`: the default 2145649 control periods x (1 + 9 obstacles) = 21456490 is more than 2e7"),
    ("helix torsion", {"path": {"type": "helix", "start": [0, 0, 0], "tangent": [1, 0, 0], "normal": [0, 1, 0],
                                "curvature": 0.002, "torsion": 5, "length": 140}},
     "field `path.torsion`: must be in [-1, 1] (1/mm), got 5"),
    ("helix curvature", {"path": {"type": "helix", "start": [0, 0, 0], "tangent": [1, 0, 0], "normal": [0, 1, 0],
                                  "curvature": 0, "torsion": 0, "length": 140}},
     "field `path.curvature`: must be in [1e-6, 1] (1/mm), got 0"),
    ("too many obstacles", {"obstacles": _obstacles(101)}, "field `obstacles`: at most 100 obstacles, got 101"),
    ("too many control points", {"path": {"type": "bezier", "control_points": [[i, 0, 0] for i in range(65)]}},
     "field `path.control_points`: must have shape (M, 3) with 2 <= M <= 64"),
    ("one control point", {"path": {"type": "bezier", "control_points": [[0, 0, 0]]}},
     "field `path.control_points`: must have shape (M, 3) with 2 <= M <= 64 (an array of M arrays of 3 numbers), "
     "got 1 point: [[0, 0, 0]]"),
]


@pytest.mark.parametrize("description, changes, expected", _WORK_CASES, ids=[c[0] for c in _WORK_CASES])
def test_work_sizes_and_path_ranges_are_bounded(description, changes, expected, tmp_path, no_jax_build):
    data = copy.deepcopy(BASE)
    for field, value in changes.items():
        *parents, last = _keys(field)
        if value is None:
            del _lookup(data, parents)[last]
        else:
            _lookup(data, parents)[last] = value
    assert expected in _refused(tmp_path, _text(data=data))


def test_the_largest_allowed_values_still_load(tmp_path):
    data = copy.deepcopy(BASE)
    data["num_steps"] = 10_000_000 // 2  # x (1 + 1 obstacle) = 1e7 <= 2e7
    data["needle"].update(k1=1e6, k2=1e6, omega_max=1e4, dt=1.0, phi0=0.0)
    data["weights"].update(tracking=1e6, margin=0.0)
    filename = tmp_path / "edge.json"
    filename.write_text(json.dumps(data))
    setup = scenario_file.load_scenario(filename)
    assert setup.scenario.num_steps == 5_000_000 and float(setup.scenario.k1) == 1e6


# 6. Strings, booleans, null and nested arrays inside numeric arrays; booleans where a number is expected.

_ELEMENTS = ["1", "", True, False, None, [1], {"a": 1}]
_ARRAY_CASES = [(field, index, value) for field, index in (("target", 1), ("path.start", 0), ("path.tangent", 2),
                                                          ("path.bend", 1), ("obstacles[0].center", 0))
                for value in _ELEMENTS]


@pytest.mark.parametrize("field, index, value", _ARRAY_CASES,
                         ids=[f"{f}[{i}]={json.dumps(v)}" for f, i, v in _ARRAY_CASES])
def test_non_numbers_inside_numeric_arrays_are_refused(field, index, value, tmp_path, no_jax_build):
    message = _refused(tmp_path, _with(f"{field}[{index}]", value))
    assert f"field `{field}[{index}]`: must be a number in [-1e4, 1e4]" in message, message


@pytest.mark.parametrize("where, value, expected", [
    ("entry", [0, "1", 0], "field `entry[1]`: must be a number in [-1e4, 1e4] (mm), got a string \"1\""),
    ("entry", [True, 0, 0], "field `entry[0]`: must be a number in [-1e4, 1e4] (mm), got a boolean true"),
    ("control_points", [[0, 0, 0], [1, "1", 0], [2, 0, 0]],
     "field `path.control_points[1][1]`: must be a number in [-1e4, 1e4] (mm), got a string \"1\""),
    ("control_points", [[0, 0, 0], [1, 1, 0], [2, 0, False]],
     "field `path.control_points[2][2]`: must be a number in [-1e4, 1e4] (mm), got a boolean false"),
    ("control_points", [[0, 0, 0], "1,1,0", [2, 0, 0]],
     "field `path.control_points[1]`: must have shape (3,) (an array of 3 numbers), got a string \"1,1,0\""),
    ("control_points", [[0, 0, 0], [1, 1, None], [2, 0, 0]],
     "field `path.control_points[1][2]`: must be a number in [-1e4, 1e4] (mm), got null"),
])
def test_non_numbers_in_entry_and_control_points(where, value, expected, tmp_path, no_jax_build):
    data = copy.deepcopy(BASE)
    if where == "entry":
        del data["path"]
        data["entry"] = value
    else:
        data["path"] = {"type": "bezier", "control_points": value}
    message = _refused(tmp_path, _text(data=data))
    assert message.endswith(expected), message


_BOOL_FIELDS = ["needle.kappa", "needle.kappa_hat", "needle.theta0", "needle.k1", "needle.k2", "needle.phi0",
                "needle.v", "needle.dt", "needle.omega_max", "path.radius", "path.length", "target_depth",
                "obstacles[0].radius", "uncertainty.kappa_spread", "uncertainty.noise_std", "weights.target",
                "weights.reach_margin"]
_BOOL_CASES = [(field, value) for field in _BOOL_FIELDS for value in (True, False)]


@pytest.mark.parametrize("field, value", _BOOL_CASES, ids=[f"{f}={json.dumps(v)}" for f, v in _BOOL_CASES])
def test_booleans_are_not_numbers(field, value, tmp_path, no_jax_build):
    message = _refused(tmp_path, _with(field, value))
    assert f"field `{field}`: must be a number in " in message and message.endswith(
        f", got a boolean {json.dumps(value)}"), message


@pytest.mark.parametrize("value", [True, False])
def test_booleans_are_not_step_counts(value, tmp_path, no_jax_build):
    assert "field `num_steps`: must be an integer in [1, 1e7]" in _refused(tmp_path, _with("num_steps", value))


# 7. Duplicate keys, in any object.

_DUPLICATES = [("", "name", '"again"'), ("", "needle", "{}"), ("needle", "kappa", "0.002"),
               ("needle", "dt", "0.02"), ("path", "type", '"line"'), ("path", "radius", "130.0"),
               ("obstacles[0]", "radius", "5.0"), ("uncertainty", "offset_std", "0.1"),
               ("weights", "margin", "2.0"), ("", "obstacles", "[]")]


@pytest.mark.parametrize("where, key, literal", _DUPLICATES, ids=[f"{w or 'top'}.{k}" for w, k, _ in _DUPLICATES])
def test_duplicate_keys_are_refused(where, key, literal, tmp_path, no_jax_build):
    data = copy.deepcopy(BASE)
    (_lookup(data, _keys(where)) if where else data)[_MARK] = _MARK  # after the first `key`
    text = json.dumps(data, indent=1).replace(f'"{_MARK}": "{_MARK}"', f'"{key}": {literal}')
    field = f"{where}.{key}" if where else key
    assert f"field `{field}`: duplicate key (given more than once in this object)" in _refused(tmp_path, text)


def test_a_duplicate_key_where_no_object_belongs_is_still_refused(tmp_path, no_jax_build):
    assert "field `colour`: unknown field" in _refused(tmp_path, _text("colour", '{"a": 1, "a": 2}'))
    assert "field `target`: must have shape (3,)" in _refused(tmp_path, _text("target", '{"a": 1, "a": 2}'))


# 8. NaN and Infinity literals (Python's json reads them; JSON has no such numbers).

_CONSTANT_CASES = [(field, literal) for field in ("needle.kappa", "needle.dt", "path.radius", "target[1]",
                                                  "path.start[0]", "obstacles[0].radius", "obstacles[0].center[2]",
                                                  "target_depth", "uncertainty.offset_std", "weights.margin")
                   for literal in ("NaN", "Infinity", "-Infinity")]


@pytest.mark.parametrize("field, literal", _CONSTANT_CASES, ids=[f"{f}={v}" for f, v in _CONSTANT_CASES])
def test_nan_and_infinity_literals_are_refused(field, literal, tmp_path, no_jax_build):
    message = _refused(tmp_path, _text(field, literal))
    assert message.endswith(f"field `{field}`: must be finite, got {literal} (not a JSON number)"), message


@pytest.mark.parametrize("field, expected", [("num_steps", "must be an integer in [1, 1e7]"),
                                             ("name", "must be a string, got NaN (not a JSON number)"),
                                             ("path.type", "must be one of"),
                                             ("target", "must have shape (3,)")])
def test_nan_where_no_number_belongs(field, expected, tmp_path, no_jax_build):
    message = _refused(tmp_path, _text(field, "NaN"))
    assert f"field `{field}`: {expected}" in message, message


# 9. Files that are not readable regular files, or too large.

def _directory(tmp_path):
    (tmp_path / "dir.json").mkdir()
    return tmp_path / "dir.json", "cannot read the scenario file (it is a directory)"


def _missing(tmp_path):
    return tmp_path / "missing.json", "cannot read the scenario file (No such file or directory)"


def _under_a_file(tmp_path):
    (tmp_path / "file").write_text("{}")
    return tmp_path / "file" / "x.json", "cannot read the scenario file (Not a directory)"


def _dangling_link(tmp_path):
    os.symlink(tmp_path / "nowhere.json", tmp_path / "link.json")
    return tmp_path / "link.json", "cannot read the scenario file (No such file or directory)"


def _fifo(tmp_path):
    os.mkfifo(tmp_path / "fifo.json")  # opening it would block: refused before
    return tmp_path / "fifo.json", "cannot read the scenario file (not a regular file)"


def _device(tmp_path):
    return "/dev/zero", "cannot read the scenario file (not a regular file)"


def _nul_in_name(tmp_path):
    return str(tmp_path / "a\x00b.json"), "cannot read the scenario file (embedded null byte)"


def _huge(tmp_path):
    with open(tmp_path / "huge.json", "wb") as handle:
        handle.write(b'{"name": "' + b"x" * 10_000_000 + b'"}')
    return tmp_path / "huge.json", "the file is too large for a scenario file (10000012 bytes, at most 10000000)"


def _huge_sparse(tmp_path):
    with open(tmp_path / "sparse.json", "wb") as handle:
        handle.truncate(1 << 34)  # a 16 GiB hole: nothing is read
    return tmp_path / "sparse.json", f"the file is too large for a scenario file ({1 << 34} bytes"


_FILES = [_directory, _missing, _under_a_file, _dangling_link, _fifo, _device, _nul_in_name, _huge, _huge_sparse]


@pytest.mark.parametrize("make", _FILES, ids=[f.__name__.strip("_") for f in _FILES])
def test_files_that_cannot_be_read_are_one_line(make, tmp_path, no_jax_build):
    filename, expected = make(tmp_path)
    if not os.path.exists("/dev/zero") and make is _device:
        pytest.skip("no /dev/zero")
    with pytest.raises(scenario_file.ScenarioFileError) as error:
        scenario_file.load_scenario(filename)
    message = str(error.value)
    assert "\n" not in message and message.isprintable(), message
    assert message.startswith(str(filename).replace("\x00", "\\x00") + ": ") and expected in message, message


def test_an_unreadable_file_is_one_line(tmp_path, monkeypatch, no_jax_build):
    filename = tmp_path / "secret.json"
    filename.write_text(BASE_TEXT)
    filename.chmod(0)
    if os.access(filename, os.R_OK):  # root reads anything: make the open fail as it would for a user

        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(scenario_file, "open", refuse, raising=False)
    with pytest.raises(scenario_file.ScenarioFileError) as error:
        scenario_file.load_scenario(filename)
    assert str(error.value) == f"{filename}: cannot read the scenario file (Permission denied)"


def test_control_characters_in_keys_and_the_file_name_stay_on_one_line(tmp_path, no_jax_build):
    message = _refused(tmp_path, _text("needle.ga\nin\u2028" + "x" * 500, "1"), name="a\nb\tc.json")
    assert message.startswith(f"{tmp_path}/a\\nb\\tc.json: field `needle.ga\\nin\\u2028xxx"), message
    assert "unknown field" in message


# End to end: the tuning CLI exits 2 with one line on stderr, before any output folder or compilation.

_CLI_CASES = [
    ("400-digit integer", _text("needle.k1", "1" + "0" * 400), "field `needle.k1`: must be a number"),
    ("5000-digit integer", _text("num_steps", "1" * 5000), "field `num_steps`: must be an integer"),
    ("nested 5000 deep", _text("target", "[" * 5000 + "]" * 5000), "the file is nested too deeply"),
    ("latin-1", BASE_TEXT.replace('"obstacle"', '"t\u00e9l\u00e9"').encode("latin-1"),
     "the file is not UTF-8 JSON"),
    ("utf-16", BASE_TEXT.encode("utf-16"), "the file is not UTF-8 JSON"),
    ("type [1]", _with("path.type", [1]), "field `path.type`: must be one of"),
    ("escaping name", _with("name", "/../../escaped"), "field `name`: must be 1 to 64 characters"),
    ("NUL in name", _with("name", "a\x00b"), "field `name`: must be 1 to 64 characters"),
    ("num_steps 1e12", _text("num_steps", "1e12"), "field `num_steps`: must be an integer in [1, 1e7]"),
    ("dt 1e-8", _text("needle.dt", "1e-8"), "field `needle.dt`: must be in [1e-5, 1] (s), got 1e-08"),
    ("string in target", _with("target", [140, "0", 0]), "field `target[1]`: must be a number"),
    ("duplicate key", BASE_TEXT.replace('"kappa": 0.002,', '"kappa": 0.002, "kappa": 0.003,'),
     "field `needle.kappa`: duplicate key"),
    ("NaN", _text("needle.kappa", "NaN"), "field `needle.kappa`: must be finite, got NaN"),
    ("directory", None, "cannot read the scenario file (it is a directory)"),
    ("too large", b" " * 10_000_001, "the file is too large for a scenario file"),
]


@pytest.fixture(scope="module")
def optimize_gains():
    from jneedle.cli import tune  # the program behind tuning/optimize_gains.py

    return tune


@pytest.mark.parametrize("description, content, expected", _CLI_CASES, ids=[c[0] for c in _CLI_CASES])
def test_the_tuning_cli_exits_2_with_one_line(description, content, expected, optimize_gains, tmp_path, monkeypatch,
                                              capsys, no_jax_build):
    import jax

    def refuse(*args, **kwargs):
        raise AssertionError("a bad file reached the tuning problem")

    monkeypatch.setattr(tuning, "problem_from_scenario", refuse)
    monkeypatch.chdir(tmp_path)
    filename = tmp_path / "bad.json"
    if content is None:
        filename.mkdir()
    elif isinstance(content, bytes):
        filename.write_bytes(content)
    else:
        filename.write_text(content, encoding="utf-8")
    x64 = jax.config.jax_enable_x64
    try:
        with pytest.raises(SystemExit) as exit_info:
            optimize_gains.main(["--scenario", str(filename), "--steps", "0", "--no-plots"] +
                                (["--x64"] if x64 else []))
    finally:
        jax.config.update("jax_enable_x64", x64)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and captured.err.endswith("\n"), captured.err
    assert lines[0].startswith(f"optimize_gains: error: {filename}: ") and expected in lines[0], lines[0]
    assert captured.out == ""
    assert sorted(os.listdir(tmp_path)) == ["bad.json"]  # no runs/ folder, nothing escaped
    assert not os.path.exists(os.path.join(os.path.dirname(str(tmp_path)), "escaped"))
