"""`cf-bench codegen-fuzz`: the C generator against hostile model metadata, at length.

    cf-bench codegen-fuzz --examples 10000

Hypothesis writes arbitrary strings (and pieces of C: comment ends, trigraphs, line splices,
quotes, full-width digits) into every metadata key of the shipped model, or removes keys,
then generates C from it. Each outcome must be one of two: a refusal (``CodegenError``, which
cf-export prints as one line with exit 2), or C whose tokens outside comments and literals
(``runtime.controllers.c_tokens.shape``) equal those of the clean model's C, and a manifest that matches
it. Anything else (another exception, C of another shape) is a finding, printed with the
example that shows it. tests/train/export/test_codegen_c_hostile.py runs the same property on a few hundred
examples; this runs as many as asked.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from runtime.common.atomic import write_json_atomic
from runtime.common.output_paths import check_outputs
from runtime.controllers.c_tokens import shape
from train.export import codegen_c

FRAGMENTS = ("*/", "/*", "//", "\n", "\r", "??/", "??=", "??<", "\\", '"', "'", "#", "#define X 1", "}", "{",
             ";", "0.1", "0.05", "1", "1e-3", "nan", "inf", "-0.1", "0", "1e6", "1e-30", "\uff10.\uff11", " ",
             "\t", "\x00", "\x0b", "default", "paper", "(seed 1)", '(void)system("touch PWNED");',
             "__attribute__((constructor)) static void cf_evil(void) {}", "\u2028", "\ufeff", "${dt_s}", "$",
             "%s", "-", "+", "e", ".", ",", "()", "\u00e9", "\U0001f600")
"""Pieces that a C comment, a macro or a number parser could take for something else."""

PERIODS = ("0.1", "0.05", "1", "1.0", "0.001", "0.25", "0.1000000001")
"""Periods the one rule accepts: a hostile model may declare them too (its C then has other numbers)."""


def clean_model():
    import onnx

    from runtime.controllers.onnx_policy import default_model_path

    return onnx.load(str(default_model_path()), load_external_data=False)


def hostile_metadata(keys: list[str]):
    """A hypothesis strategy: {metadata key: new value, or None to remove it}, one to four keys."""
    from hypothesis import strategies as st

    fragment_text = st.lists(st.sampled_from(FRAGMENTS), min_size=1, max_size=6).map("".join)
    grammar_text = st.one_of(*(st.from_regex(g, fullmatch=True) for g, _ in codegen_c.C_METADATA.values()))
    value = st.one_of(st.text(max_size=60), fragment_text, grammar_text, st.sampled_from(PERIODS), st.none())
    names = st.one_of(st.sampled_from(keys), st.text(min_size=1, max_size=12))
    return st.dictionaries(names, value, min_size=1, max_size=4)


class Finding(AssertionError):
    """The generator wrote C of another shape, or failed with something else than a refusal."""


def _with(model, changes: dict[str, str | None]):
    m = type(model)()
    m.CopyFrom(model)
    kept = [(p.key, p.value) for p in m.metadata_props if p.key not in changes]
    del m.metadata_props[:]
    for key, value in kept + [(k, v) for k, v in changes.items() if v is not None]:
        entry = m.metadata_props.add()
        entry.key, entry.value = key, value
    return m


class Checker:
    """The property, with counts: refused, accepted with the clean C's shape."""

    def __init__(self) -> None:
        self.model = clean_model()
        blob = self.model.SerializeToString()
        self.clean_sha = hashlib.sha256(blob).hexdigest()
        clean = codegen_c.generate_from_bytes(blob, "ddpg_default.onnx", "clean model")
        self.shapes = {name: shape(text) for name, text in clean.items() if name != codegen_c.MANIFEST}
        self.keys = [p.key for p in self.model.metadata_props]
        self.counts = {"refused": 0, "accepted": 0}
        self._seen: dict[str, list[str]] = {}

    def _shape(self, text: str, sha: str) -> list[str]:
        # the changed model's hash stands where the clean model's does (a comment and a string literal);
        # one 64-hex-digit word for another tokenizes alike, and it lets equal texts share one tokenization
        text = text.replace(sha, self.clean_sha)
        if text not in self._seen:
            self._seen = self._seen if len(self._seen) < 256 else {}
            self._seen[text] = shape(text)
        return self._seen[text]

    def check(self, changes: dict[str, str | None]) -> str:
        """'refused' or 'accepted'; Finding otherwise."""
        model = _with(self.model, changes)
        try:
            blob = model.SerializeToString()
        except Exception:  # protobuf refuses text that is not UTF-8: no model file can hold it
            return "unwritable"
        try:
            files = codegen_c.generate_from_bytes(blob, "ddpg_default.onnx", "model")
        except codegen_c.CodegenError as exc:
            if "\n" in str(exc):
                raise Finding(f"refusal of more than one line for {changes!r}: {str(exc)!r}") from None
            self.counts["refused"] += 1
            return "refused"
        except Exception as exc:
            raise Finding(f"{type(exc).__name__} (not a refusal) for {changes!r}: {exc}") from exc
        sha = hashlib.sha256(blob).hexdigest()
        for name, clean in self.shapes.items():
            if self._shape(files[name], sha) != clean:
                raise Finding(f"{name} of another shape than the clean model's for {changes!r}")
        if files[codegen_c.MANIFEST] != codegen_c.manifest_text({k: files[k] for k in self.shapes}):
            raise Finding(f"manifest does not match for {changes!r}")
        self.counts["accepted"] += 1
        return "accepted"


def run(examples: int, seed: int = 0) -> dict[str, Any]:
    """The property over ``examples`` hypothesis examples; raises Finding on the first finding."""
    from hypothesis import HealthCheck, given
    from hypothesis import seed as hseed
    from hypothesis import settings

    checker = Checker()

    @hseed(seed)
    @settings(max_examples=examples, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck))
    @given(hostile_metadata(checker.keys))
    def prop(changes):
        checker.check(changes)

    t0 = time.perf_counter()
    prop()
    return {"examples": examples, "seed": seed, **checker.counts, "findings": 0,
            "seconds": round(time.perf_counter() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench codegen-fuzz", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--examples", type=int, default=10_000, help="hypothesis examples to run (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="hypothesis seed (default 0)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.examples < 1:
        p.error("--examples must be >= 1")
    check_outputs({"--json": args.json})
    try:
        import hypothesis  # noqa: F401
    except ImportError:
        print("cf-bench codegen-fuzz: error: needs hypothesis (pip install -e '.[test]')", file=sys.stderr)
        return 2
    try:
        result = run(args.examples, args.seed)
    except Finding as exc:
        print(f"cf-bench codegen-fuzz: FINDING: {exc}")
        return 1
    print(json.dumps(result))
    if args.json:
        write_json_atomic(args.json, result, indent=2)
    print(f"{result['examples']} hostile-metadata examples: {result['refused']} refused, {result['accepted']} "
          f"accepted with the clean C's token shape, 0 findings ({result['seconds']} s)")
    return 0
