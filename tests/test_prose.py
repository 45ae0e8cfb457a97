"""The library's prose says what and why, never what a run measured: no docstring, comment or help text in
``efn_jax``, ``envs``, train.py or eval.py carries a measured result (a success rate, a timing, a speed-up, a card,
a date, a before -> after). Measurements live in RESULTS.md and bench/results/README.md with their command, card
and date. Read from the source: docstrings with ``ast``, comments with ``tokenize``, help texts as the string
arguments of ``help=``, ``description=`` and ``epilog=`` and the ``*_HELP`` constants and flag tables the command
lines build their help from."""
import ast
import io
import pathlib
import re
import tokenize

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
FILES = sorted([*(ROOT / "efn_jax").rglob("*.py"), *(ROOT / "envs").rglob("*.py"), ROOT / "train.py",
                ROOT / "eval.py"])
CLIS = ("train.py", "eval.py")
HELP_KEYWORDS = ("help", "description", "epilog")

_NUMBER = r"[-+]?\d[\d,]*(?:\.\d+)?"
MEASURED = {
    # a rate: a percentage other than the confidence level of the intervals the library computes
    "a percentage": re.compile(r"(?<![\w.])(?!95\s?%)\d+(?:\.\d+)?\s?%"),
    "a timing": re.compile(r"(?<![\w.])\d[\d,]*(?:\.\d+)?\s?(?:ns|us|µs|ms|s|sec|secs|seconds?|min|mins|minutes?|"
                           r"h|hrs?|hours?)\b(?!-)"),
    "a speed-up": re.compile(r"(?<![\w.])\d+(?:\.\d+)?\s?x (?:faster|slower|speed|fewer|more|less)\b|speed-?up",
                             re.I),
    # where something ran: "on an H200" (a card's name alone, as in a table of its limits, is no result)
    "a card": re.compile(r"\b(?:on|with) (?:an? |the |one |\d+ )?(?:NVIDIA )?(?:[GH]H?\d00|A100|A800|V100|P100|L4|"
                         r"L40S?|T4|RTX ?\d{3,4}|TPU ?v\d\w*)s?\b", re.I),
    "a date": re.compile(r"\b20\d\d-\d\d-\d\d\b|\b(?:Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Oct|Nov|Dec)[a-z]* "
                         r"\d{1,2},? 20\d\d\b"),
    "a before -> after": re.compile(rf"{_NUMBER}\s?%?\s?(?:->|→)\s?{_NUMBER}"),
    "a lab note": re.compile(r"\b(?:has|have|was|were) not been (?:re-?)?measured\b|\bnot (?:re-?)?measured\b|"
                             r"\bmeasured\s*[:(]|\(measured\b|(?:^|\. )Measured\b|\bevery measured\b|"
                             r"\bwe (?:measured|found|saw|ran)\b|\b(?:fell|rose|dropped|climbed) (?:from )?\d", re.I),
}


def measurements(text: str) -> list[str]:
    """Each measured result ``text`` states, as "what: the words"."""
    return [f"{what}: {m.group(0)!r}" for what, pattern in MEASURED.items() for m in pattern.finditer(text)]


def _strings(node: ast.AST) -> list[str]:
    """The literal text of an expression: its string constants and the constant parts of its f-strings."""
    return [sub.value for sub in ast.walk(node) if isinstance(sub, ast.Constant) and isinstance(sub.value, str)]


def docstrings(tree: ast.AST) -> list[tuple[int, str]]:
    return [(node.body[0].lineno, text) for node in ast.walk(tree)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and (text := ast.get_docstring(node, clean=False))]


def comments(source: str) -> list[tuple[int, str]]:
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    return [(tok.start[0], tok.string) for tok in tokens if tok.type == tokenize.COMMENT]


def help_texts(tree: ast.AST, is_cli: bool) -> list[tuple[int, str]]:
    """``help=``/``description=``/``epilog=`` arguments and ``*_HELP`` constants anywhere; in a command line also
    the flag tables its help is built from (module-level constants holding strings)."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            found += [(kw.value.lineno, s) for kw in node.keywords if kw.arg in HELP_KEYWORDS
                      for s in _strings(kw.value)]
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id.endswith("_HELP")
                                                for t in node.targets):
            found += [(node.lineno, s) for s in _strings(node.value)]
    if is_cli:
        found += [(node.lineno, s) for node in tree.body if isinstance(node, ast.Assign) for s in _strings(node.value)]
    return found


def prose(path: pathlib.Path) -> list[tuple[str, int, str]]:
    """(kind, line, text) of every docstring, comment and help text of a file."""
    source = path.read_text()
    tree = ast.parse(source)
    return ([("docstring", line, text) for line, text in docstrings(tree)]
            + [("comment", line, text) for line, text in comments(source)]
            + [("help", line, text) for line, text in help_texts(tree, path.name in CLIS)])


def test_the_finder_sees_each_kind_of_measurement():
    measured = ("success fell 41% -> 0%", "an epoch takes 5.7 s", "on an H200", "seen on 2026-12-23",
                "3.2x faster than brax", "which of them matters has not been measured", "reward -0.10 -> +0.12",
                "compiles in 42 s instead of 74 s", "(measured: flat success)",
                "Measured (a probe, CPU): R^2 0.90", "success fell from 67 to 20", "Every measured figure")
    for text in measured:
        assert measurements(text), text
    plain = ("success % [95% Wilson interval]", "a 95% interval", "the 1-s resolution of the clock",
             "--max_minutes stops training", "Sec. 3.2, Eq. 13", "at most 600 lines", "x0 -> x1 of the plan",
             "the d95 measured on the training bank", "sm_90 tiles", "FIFO ring of 2e5 transitions",
             "an H100's limit of 232448 bytes", "device_kind 'NVIDIA H100 80GB HBM3'")
    for text in plain:
        assert not measurements(text), (text, measurements(text))


def test_the_reader_finds_docstrings_comments_and_help(tmp_path):
    path = tmp_path / "train.py"
    path.write_text('"""Doc 1."""\nFLAGS = (("seed", "help one"),)\n\n\ndef f():\n    """Doc 2."""\n'
                    '    p.add_argument("--x", help="help " f"two {y}")  # a comment\n')
    texts = {(kind, text) for kind, _, text in prose(path)}
    assert {("docstring", "Doc 1."), ("docstring", "Doc 2."), ("comment", "# a comment"), ("help", "help one"),
            ("help", "help two ")} <= texts


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_prose_carries_a_measured_result(path):
    found = [f"{path.relative_to(ROOT)}:{line} ({kind}) {m}" for kind, line, text in prose(path)
             for m in measurements(text)]
    assert found == [], "\n".join(found)
