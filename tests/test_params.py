"""Parameter resolution: defaults < --params FILE.yaml < --set key=value (DESIGN.md section 3)."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from binpick_cli import params
from binpick_cli.errors import InputError


@dataclasses.dataclass(frozen=True)
class DemoParams:
    count: int = 3
    radius_m: float = 0.5
    label: str = "abc"
    enabled: bool = False
    range_m: tuple[float, float] = (0.1, 0.2)
    names: tuple[str, ...] = ("a",)

    def __post_init__(self):
        if self.range_m[0] > self.range_m[1]:
            raise ValueError("range_m: minimum must not exceed maximum")


def write(tmp_path, text: str, name: str = "p.yaml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_defaults():
    p = params.resolve(DemoParams)
    assert p == DemoParams()
    assert p.count == 3 and p.range_m == (0.1, 0.2) and p.names == ("a",)


def test_file_overrides_defaults(tmp_path):
    f = write(tmp_path, "count: 5\nradius_m: 1\nnames: [x, y, z]\nrange_m: [0, 2.5]\n")
    p = params.resolve(DemoParams, f)
    assert p == DemoParams(count=5, radius_m=1.0, names=("x", "y", "z"), range_m=(0.0, 2.5))
    assert isinstance(p.radius_m, float)  # int in YAML coerced to the float field
    assert isinstance(p.range_m, tuple) and isinstance(p.names, tuple)
    assert p.label == "abc"  # untouched fields keep their defaults


def test_set_overrides_file(tmp_path):
    f = write(tmp_path, "count: 5\nlabel: from_file\n")
    p = params.resolve(DemoParams, f, ["count=7"])
    assert p.count == 7
    assert p.label == "from_file"
    # the last --set wins
    assert params.resolve(DemoParams, f, ["count=7", "count=9"]).count == 9


def test_empty_file_means_defaults(tmp_path):
    f = write(tmp_path, "")
    assert params.resolve(DemoParams, f) == DemoParams()


@pytest.mark.parametrize("item, field, value", [
    ("count=4", "count", 4),
    ("radius_m=2", "radius_m", 2.0),
    ("radius_m=0.25", "radius_m", 0.25),
    ("range_m=[0.1, 0.2]", "range_m", (0.1, 0.2)),
    ("range_m=[1,3]", "range_m", (1.0, 3.0)),
    ("radius_m=1e6", "radius_m", 1e6),  # YAML 1.1 reads exponents without a dot as strings
    ("radius_m=-2.5E-3", "radius_m", -0.0025),
    ("range_m=[1e-3, .5e1]", "range_m", (0.001, 5.0)),
    ("label=1e6", "label", "1e6"),
    ("names=[a,b]", "names", ("a", "b")),
    ("names=[]", "names", ()),
    ("enabled=true", "enabled", True),
    ("enabled=false", "enabled", False),
    ("label=hello world", "label", "hello world"),
    ("label=123", "label", "123"),  # a string field takes the text, not the YAML int
    ("label=", "label", ""),
    ("label=a=b", "label", "a=b"),  # only the first '=' separates
])
def test_set_yaml_parsing(item, field, value):
    p = params.resolve(DemoParams, None, [item])
    got = getattr(p, field)
    assert got == value
    assert type(got) is type(value)


def test_unknown_key_in_file_suggests_closest(tmp_path):
    f = write(tmp_path, "count: 1\nradius: 0.3\n")
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, f)
    msg = str(exc.value)
    assert "did you mean 'radius_m'" in msg
    assert str(f) in msg
    assert exc.value.field == "radius"
    assert exc.value.exit_code == 2


def test_unknown_key_in_set_suggests_closest():
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, None, ["enabeld=true"])
    msg = str(exc.value)
    assert "did you mean 'enabled'" in msg
    assert "--set" in msg
    assert "enabeld" in msg


def test_unknown_key_without_close_match():
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, None, ["zzzzzzzz=1"])
    assert "zzzzzzzz" in str(exc.value)
    assert "did you mean" not in str(exc.value)


@pytest.mark.parametrize("item, field", [
    ("count=abc", "count"),
    ("count=2.5", "count"),
    ("count=true", "count"),
    ("radius_m=abc", "radius_m"),
    ("radius_m=true", "radius_m"),
    ("radius_m=1e", "radius_m"),
    ("radius_m=e5", "radius_m"),
    ("count=1e3", "count"),
    ("enabled=1", "enabled"),
    ("range_m=0.1", "range_m"),
    ("range_m=[0.1, 0.2, 0.3]", "range_m"),
    ("range_m=[a, 0.2]", "range_m[0]"),
    ("names=[1, 2]", "names[0]"),
])
def test_wrong_type_in_set_names_the_field(item, field):
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, None, [item])
    assert exc.value.field == field
    assert f"{field}:" in str(exc.value)
    assert "--set" in str(exc.value)


def test_wrong_type_in_file_names_file_and_field(tmp_path):
    f = write(tmp_path, "count: many\n")
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, f)
    assert exc.value.field == "count"
    assert str(f) in str(exc.value) and "count" in str(exc.value)
    assert "integer" in str(exc.value)


def test_post_init_value_error_becomes_input_error():
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, None, ["range_m=[0.5, 0.1]"])
    assert exc.value.field == "range_m"
    assert str(exc.value) == "--set: range_m: minimum must not exceed maximum"


def test_cross_field_error_names_the_params_file(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("range_m: [0.5, 0.1]\n")
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, path)
    assert str(exc.value) == f"{path}: range_m: minimum must not exceed maximum"


def test_bad_set_syntax_and_bad_files(tmp_path):
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, None, ["count"])
    assert "--set" in str(exc.value)
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, tmp_path / "missing.yaml")
    assert "missing.yaml" in str(exc.value)
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, write(tmp_path, "[1, 2]\n", "list.yaml"))
    assert "list.yaml" in str(exc.value)
    with pytest.raises(InputError) as exc:
        params.resolve(DemoParams, write(tmp_path, "count: [1\n", "broken.yaml"))
    assert "broken.yaml" in str(exc.value) and "YAML" in str(exc.value)


def test_to_dict_and_to_yaml_round_trip(tmp_path):
    p = DemoParams(count=11, radius_m=0.125, label="123", enabled=True, range_m=(0.0, 4.0), names=("p", "q"))
    d = params.to_dict(p)
    assert d == {"count": 11, "radius_m": 0.125, "label": "123", "enabled": True,
                 "range_m": [0.0, 4.0], "names": ["p", "q"]}
    text = params.to_yaml(p)
    assert list(yaml.safe_load(text)) == [f.name for f in dataclasses.fields(DemoParams)]  # field order kept
    f = write(tmp_path, text, "printed.yaml")
    assert params.resolve(DemoParams, f) == p
    # the defaults round-trip too
    f2 = write(tmp_path, params.to_yaml(DemoParams()), "defaults.yaml")
    assert params.resolve(DemoParams, f2) == DemoParams()
