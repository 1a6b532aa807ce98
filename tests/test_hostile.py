"""Hostile scene files: random damage to a valid scene never gives a traceback, a hang or
exit code 1 — only a valid scene (exit 0) or one ``error:`` line (exit 2).

Property-based (hypothesis), driving the real command line in-process
(``portopt_core.cli.main``) and the real reader (``scene_from_json``). Damage: keys
deleted, unknown keys added, values replaced by random JSON of any type (huge and tiny
numbers, NaN/Infinity literals, strings, lists, deep nesting), numbers nudged into
plausible but wrong places (to reach the geometry checks), the text truncated at a random
byte, bytes flipped, inserted or cut, nesting bombs and oversized files.

Deterministic for CI (``derandomize=True``, no example database). The number of damaged
scenes tried and their outcomes are printed at the end of the module (``-s`` not needed).
``PORTOPT_HOSTILE_SCALE=10`` runs ten times as many examples.
"""

from __future__ import annotations

import copy
import json
import math
import os
import signal
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from portopt_core.case.io import default_scene, scene_from_json
from portopt_core.case.scene import (
    MAX_JSON_DEPTH,
    MAX_PORTS,
    MAX_SCENE_BYTES,
    Scene,
    scene_from_dict,
)
from portopt_core.cli import main
from portopt_core.errors import SceneError

SCALE = float(os.environ.get("PORTOPT_HOSTILE_SCALE", "1"))
DEFAULT_DOC: dict[str, Any] = default_scene().to_dict()
DEFAULT_TEXT = json.dumps(DEFAULT_DOC, indent=1)
DEFAULT_BYTES = DEFAULT_TEXT.encode("utf-8")
#: Wall-clock limit of one example [s]; hypothesis' own deadline only reports a slow
#: example after it finished, this one interrupts a real hang.
HANG_S = 10.0

HOSTILE = settings(
    derandomize=True,
    database=None,
    deadline=2000,  # [ms] per example
    print_blob=True,
    # capsys is read and reset inside every example (readouterr), so sharing the
    # function-scoped fixture between examples is safe; data_too_large: bombs are big.
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
    ],
)


def examples(n: int) -> int:
    return max(1, int(n * SCALE))


# ------------------------------------------------------------------ bookkeeping
TRIED: Counter[str] = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    total = sum(v for k, v in TRIED.items() if k.endswith(":tried"))
    lines = [f"hostile scenes: {total} damaged scenes tried, all handled"]
    lines += [f"  {k}: {v}" for k, v in sorted(TRIED.items())]
    # Past pytest's capture, so the closing note's figure shows in every run.
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled():
        print("\n" + "\n".join(lines))


class Hang(BaseException):
    """An example ran longer than HANG_S; BaseException so the CLI cannot swallow it."""


@contextmanager
def hang_guard(seconds: float = HANG_S) -> Iterator[None]:
    def on_alarm(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise Hang(f"no result after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ------------------------------------------------------------------ strategies
INTERESTING_NUMBERS = [
    0,
    -0.0,
    -1,
    5e-324,
    1e-300,
    1e-12,
    1e300,
    -1e300,
    1.7976931348623157e308,
    2**63,
    10**30,
    -(10**400),
    10**400,
]

#: Numbers of every size and sign, extremes overweighted: where counts, norms and ratios
#: overflow (span / 5e-324 = inf) or underflow (1e-200 ** 2 = 0).
numbers = st.one_of(
    st.sampled_from(INTERESTING_NUMBERS),
    st.floats(min_value=5e-324, max_value=1e-290),
    st.floats(min_value=1e290, max_value=1.7976931348623157e308),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2.0, 2.0),
    st.integers(),
)

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(INTERESTING_NUMBERS),
    st.floats(-2.0, 2.0),  # plausible magnitudes: pass the schema, reach the geometry
    st.text(max_size=40),
    st.sampled_from(["", " ", "\n", "\x00", "../../etc/passwd", "<script>", "NaN", "0.11"]),
)
json_values = st.recursive(
    json_scalars,
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def nested(depth: int, leaf: Any = 0) -> Any:
    """A value nested ``depth`` levels deep, alternating lists and objects."""
    value = leaf
    for i in range(depth):
        value = [value] if i % 2 else {"k": value}
    return value


def paths(doc: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """Every path into ``doc`` (containers and leaves), root excluded."""
    if isinstance(doc, dict):
        items = list(doc.items())
    elif isinstance(doc, list):
        items = list(enumerate(doc))
    else:
        return
    for k, v in items:
        yield (*prefix, k)
        yield from paths(v, (*prefix, k))


def get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


@st.composite
def damaged_docs(draw: st.DrawFn) -> Any:
    """The default scene document with 1–4 structural mutations."""
    doc: Any = copy.deepcopy(DEFAULT_DOC)
    for _ in range(draw(st.integers(1, 4))):
        all_paths = list(paths(doc))
        op = draw(
            st.sampled_from(
                ["delete", "replace", "add", "nudge", "number", "number", "deep", "root"]
            )
        )
        if op == "root" or not all_paths:
            doc = draw(json_values)
            continue
        path = draw(st.sampled_from(all_paths))
        parent, last = get(doc, path[:-1]), path[-1]
        if op == "delete":
            del parent[last]
        elif op == "replace":
            parent[last] = draw(json_values)
        elif op == "deep":
            parent[last] = nested(draw(st.integers(1, 60)), draw(json_scalars))
        elif op == "add":
            target = parent if not isinstance(get(doc, path), (dict, list)) else get(doc, path)
            if isinstance(target, dict):
                known = list(target) or ["x"]
                key = draw(
                    st.one_of(
                        st.text(max_size=12),
                        st.sampled_from(known).map(lambda k: k + "_x"),
                        st.sampled_from(known).map(lambda k: k.removesuffix("_m")),
                    )
                )
                target[key] = draw(json_values)
            else:
                target.append(draw(json_values))
        elif op == "number":
            leaves = [p for p in all_paths if type(get(doc, p)) in (int, float)]
            if leaves:
                p = draw(st.sampled_from(leaves))
                get(doc, p[:-1])[p[-1]] = draw(numbers)
        elif op == "nudge":
            numeric = [
                p
                for p in all_paths
                if type(get(doc, p)) in (int, float) and abs(get(doc, p)) <= 1e6
            ]
            if not numeric:
                continue
            p = draw(st.sampled_from(numeric))
            factor = draw(st.sampled_from([-1.0, 0.0, 0.5, 2.0, 10.0, 100.0, 1e-3]))
            get(doc, p[:-1])[p[-1]] = get(doc, p) * factor + draw(st.floats(-0.3, 0.3))
    return doc


def dump(doc: Any) -> bytes:
    """JSON text of ``doc``; Python's json writes NaN/Infinity literals for such floats."""
    return json.dumps(doc, indent=1).encode("utf-8")


@st.composite
def damaged_bytes(draw: st.DrawFn) -> bytes:
    """The default scene's text with byte-level damage."""
    data = bytearray(DEFAULT_BYTES)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "cut", "token"]))
        i = draw(st.integers(0, len(data)))
        if op == "truncate":
            data = data[:i]
        elif op == "flip" and i < len(data):
            data[i] ^= draw(st.integers(1, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "cut":
            data[i : i + draw(st.integers(1, 40))] = b""
        elif op == "token":
            tok = draw(
                st.sampled_from(
                    [
                        b"[",
                        b"]",
                        b"{",
                        b"}",
                        b'"',
                        b"\\",
                        b",",
                        b":",
                        b"NaN",
                        b"-Infinity",
                        b"1e999",
                        b"\xff",
                        b"\xc3",
                        b"\x00",
                    ]
                )
            )
            data[i:i] = tok
    return bytes(data)


@st.composite
def bombs(draw: st.DrawFn) -> bytes:
    """Nesting bombs and oversized files, alone or inside the default scene."""
    kind = draw(st.sampled_from(["balanced", "open", "objects", "in_scene", "big", "big_string"]))
    n = draw(st.sampled_from([MAX_JSON_DEPTH, MAX_JSON_DEPTH + 1, 999, 1001, 5000, 100_000]))
    if kind == "balanced":
        return ("[" * n + "]" * n).encode()
    if kind == "open":
        return ("[" * n).encode()
    if kind == "objects":
        return ('{"a":' * n + "1" + "}" * n).encode()
    if kind == "in_scene":
        bomb = "[" * n + "0.11" + "]" * n
        return DEFAULT_TEXT.replace("0.11", bomb, 1).encode()
    size = draw(st.sampled_from([MAX_SCENE_BYTES - 2000, MAX_SCENE_BYTES + 1, 3 * MAX_SCENE_BYTES]))
    if kind == "big":
        return DEFAULT_BYTES + b" " * max(0, size - len(DEFAULT_BYTES))
    doc = copy.deepcopy(DEFAULT_DOC)
    doc["description"] = "x" * size
    return json.dumps(doc).encode()


any_damage = st.one_of(damaged_docs().map(dump), damaged_bytes(), bombs())


# ------------------------------------------------------------------ checks
def check_accepted(scene: Scene) -> None:
    """What an accepted scene guarantees: finite, within limits, geometry sane, re-readable."""
    for part in (scene.torso, scene.tumor, scene.robot, *scene.organs):
        for v in vars(part).values():
            if isinstance(v, np.ndarray):
                assert np.isfinite(v).all()
    assert 1 <= scene.region.size <= MAX_PORTS
    torso = scene.torso
    assert torso.contains(scene.tumor.center_m)
    assert all(torso.contains(o.center_m) for o in scene.organs)
    assert not torso.contains(scene.robot.base_xyz_m)
    assert abs(scene.region.z_min_m) <= torso.half_length_m + 1e-12
    assert abs(scene.region.z_max_m) <= torso.half_length_m + 1e-12
    assert math.isclose(float(np.linalg.norm(torso.axis)), 1.0, rel_tol=1e-12)
    assert scene_from_json(scene.to_json()) == scene  # strict JSON out (no NaN), same in


def library_verdict(data: bytes, source: str = "<upload>") -> str | None:
    """None if ``scene_from_json`` accepts ``data``, else its message (one line)."""
    try:
        with hang_guard():
            scene = scene_from_json(data, source)
    except SceneError as err:
        message = str(err)
        assert message and "\n" not in message and "Traceback" not in message
        return message
    check_accepted(scene)
    return None


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        with hang_guard():
            rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return rc, out, err


def assert_contract(rc: int, out: str, err: str) -> None:
    assert rc in (0, 2), f"exit {rc}: {err!r}"
    assert "Traceback" not in out + err
    if rc == 2:
        assert err.startswith("error: ") and err.endswith("\n"), err
        assert err.count("\n") == 1, err
        assert err[:-1].isprintable(), err


def count(test: str, outcome: str) -> None:
    TRIED[f"{test}:tried"] += 1
    TRIED[f"{test}:{outcome}"] += 1


# ------------------------------------------------------------------ tests
@pytest.fixture(scope="module")
def scene_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("hostile") / "scene.json"


@settings(HOSTILE, max_examples=examples(2500))
@given(data=any_damage)
def test_scene_check_of_a_damaged_file_exits_0_or_2_with_one_error_line(
    data: bytes, scene_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene_file.write_bytes(data)
    rc, out, err = run_cli(["scene", "--check", str(scene_file)], capsys)
    assert_contract(rc, out, err)
    verdict = library_verdict(data, f"scene file {scene_file}")
    if rc == 0:
        # The CLI says valid exactly when the reader does, and then says nothing on stderr.
        assert verdict is None and err == "" and out.startswith("ok: "), (out, err, verdict)
    else:
        # The CLI prints the reader's own message, nothing else.
        assert err == f"error: {verdict}\n"
    count("scene --check", "valid" if rc == 0 else "refused")


@settings(HOSTILE, max_examples=examples(2000))
@given(data=any_damage, as_text=st.booleans())
def test_scene_from_json_raises_only_scene_error(data: bytes, as_text: bool) -> None:
    payload: str | bytes = data
    if as_text:
        try:
            payload = data.decode("utf-8")
        except UnicodeDecodeError:
            payload = data.decode("latin-1")  # any str at all
    try:
        with hang_guard():
            scene = scene_from_json(payload, source="upload\nname.json")
    except SceneError as err:
        assert str(err) and "\n" not in str(err)
        count("scene_from_json", "refused")
        return
    check_accepted(scene)
    count("scene_from_json", "valid")


@settings(HOSTILE, max_examples=examples(1000))
@given(doc=damaged_docs())
def test_scene_from_dict_of_a_damaged_document_raises_only_scene_error(doc: Any) -> None:
    try:
        with hang_guard():
            scene = scene_from_dict(doc)
    except SceneError as err:
        assert str(err) and "\n" not in str(err)
        count("scene_from_dict", "refused")
        return
    check_accepted(scene)
    count("scene_from_dict", "valid")


class _NoSimulation:
    """Stands in for the Simulator class: building one means validation let a bad scene by."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise AssertionError("a simulation started for a scene that should have been refused")


@settings(HOSTILE, max_examples=examples(300))
@given(data=st.one_of(damaged_docs().map(dump), damaged_bytes()))
def test_simulate_with_a_bad_scene_fails_at_validation_before_any_simulation(
    data: bytes, scene_file: Path, tmp_path_factory: pytest.TempPathFactory, capsys
) -> None:
    # Only damaged scenes that are invalid: a valid one would start a (slow) simulation.
    assume(library_verdict(data) is not None)
    scene_file.write_bytes(data)
    out_file = scene_file.with_name("trajectory.json")
    out_file.unlink(missing_ok=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("portopt_core.sim.simulate.Simulator", _NoSimulation)
        argv = ["simulate", "--z", "0", "--alpha", "120", "--scene", str(scene_file)]
        rc, out, err = run_cli([*argv, "--out", str(out_file)], capsys)
    assert_contract(rc, out, err)
    assert rc == 2
    assert not out_file.exists()
    count("simulate --scene", "refused")
