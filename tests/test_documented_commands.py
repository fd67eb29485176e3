"""What README.md, CONTRIBUTING.md and docs/*.md tell a reader to run, the code accepts.

Every `python <script>.py ...` command written there, in a fenced block or in inline code, goes
through that script's own flag parser (tyro's, without running the script), and its env id must
be registered; `benchmark.py` commands also go through its checks, and every run they plan
(with its `--extra-args`) through the planned script's parser. Commands of `benchmarks/`
scripts name flags those scripts define. `diff A B` names files the repository holds, and the
diff sizes the docs quote are the code's. A renamed flag, env or file fails here, not in a
reader's shell.
"""

import contextlib
import importlib
import io
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import envs  # noqa: F401  (registers WindyGrid-v0)

import gymnasium as gym
import pytest
import tyro
from scripttools import ROOT

import benchmark

DOCS = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]
OPERATORS = {"&&", "||", "|", ";", "&"}
# `<the five run folders>`, `<time>`: stand-ins for what the reader fills in (not `[<>]`).
ANGLE_PLACEHOLDER = re.compile(r"<[^<>\s][^<>]*>")
# N, PATH, RUN, TIME, HEAD_IP, FILE in FILE.pkl: an all-capitals word that no flag value is.
CAPITAL_PLACEHOLDER = re.compile(r"(?<![\w-])[A-Z][A-Z_]*(?![\w-])")
MARK = "@PLACEHOLDER@"
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


def markdown_snippets(path: Path) -> list[str]:
    """Shell lines of a Markdown file: each line of a fenced block (continuations joined) and
    each inline code span (a span may wrap over lines). HTML comments are notes, not commands."""
    text = re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)
    snippets, prose, fenced, pending = [], [], False, ""
    for line in text.split("\n"):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            prose.append(line)
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        snippets.append(pending + line)
        pending = ""
    for span in re.findall(r"`([^`]+)`", "\n".join(prose)):
        snippets.append(" ".join(span.split()))
    return snippets


def split_commands(snippet: str) -> list[list[str]]:
    """A shell line as its simple commands (split at && | ; ...), each without leading
    VAR=value assignments; placeholders marked. [] where the line is not shell."""
    marked = ANGLE_PLACEHOLDER.sub(MARK, snippet)
    lexer = shlex.shlex(marked, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    try:
        tokens = list(lexer)
    except ValueError:  # prose in backticks with an unmatched quote
        return []
    commands, current = [], []
    for token in [*tokens, ";"]:
        if token in OPERATORS:
            while current and ENV_ASSIGNMENT.match(current[0]):
                current.pop(0)
            if current:
                commands.append(current)
            current = []
        else:
            current.append(token)
    return commands


def documented(kind: str) -> list[tuple[str, list[str]]]:
    """(where, tokens) of every documented command of a kind: "python" (python X.py ...),
    "fragment" (inline `X.py --flag ...` without python) or "diff"."""
    found = []
    for path in DOCS:
        where = path.relative_to(ROOT).as_posix()
        for snippet in markdown_snippets(path):
            for tokens in split_commands(snippet):
                head = tokens[0]
                if kind == "python" and head in ("python", "python3") and len(tokens) > 1:
                    if tokens[1].endswith(".py"):
                        found.append((where, tokens[1:]))
                    continue
                flagged = any(token.startswith("--") for token in tokens)
                fragment = head.endswith(".py") and "/" not in head and flagged
                if (kind, True) in (("fragment", fragment), ("diff", head == "diff")):
                    found.append((where, tokens))
    return found


def fill_placeholders(argv: list[str]) -> list[str]:
    return [CAPITAL_PLACEHOLDER.sub("1", token.replace(MARK, "1")) for token in argv]


def command_id(item: tuple[str, list[str]]) -> str:
    where, tokens = item
    return f"{where}: {shlex.join(tokens)}"[:150]


def parse_with_tyro(cls, argv: list[str], what: str):
    """tyro's parse of argv into cls; a failure shows tyro's own message."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            return tyro.cli(cls, args=argv)
    except SystemExit as exit:
        if exit.code == 0:  # --help
            return None
        pytest.fail(f"{what}: {shlex.join(argv)} does not parse:\n{stderr.getvalue()[-2000:]}")


def assert_env_exists(env_id: str, what: str) -> None:
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        pytest.fail(f"{what}: --env-id {env_id} is not a registered environment ({error})")


def check_script_command(script: str, argv: list[str], what: str) -> None:
    """One algorithm or tool script of the repository root: its parser, then its env id."""
    module = importlib.import_module(Path(script).stem)
    if not hasattr(module, "Args"):  # envs.py: no flags
        assert not argv, f"{what}: {script} takes no flags"
        return
    args = parse_with_tyro(module.Args, argv, what)
    if (
        args is not None and script != "eval_stats.py" and hasattr(args, "env_id")
    ):  # eval_stats': a label
        assert_env_exists(args.env_id, what)


def source_flags(path: Path) -> set[str]:
    """The long flags a benchmarks/ script defines: argparse's quoted ones and tyro's Args."""
    text = path.read_text()
    return set(re.findall(r"""["'](--[a-z][\w-]*)["']""", text)) | (
        benchmark.script_flags(path) or set()
    )


PYTHON_COMMANDS = documented("python")


def test_the_docs_hold_commands():
    # Guards the extraction itself: a parser that finds nothing would pass everything.
    scripts = {tokens[0] for _, tokens in PYTHON_COMMANDS}
    assert len(PYTHON_COMMANDS) >= 40
    assert {"benchmark.py", "eval_stats.py", "ppo_continuous_action.py"} <= scripts


@pytest.mark.parametrize("item", PYTHON_COMMANDS, ids=command_id)
def test_documented_python_command_parses(item):
    where, (script, *raw) = item
    what = f"{where}: python {script}"
    if MARK in script or CAPITAL_PLACEHOLDER.fullmatch(Path(script).stem):
        pytest.skip("a placeholder for any script")
    path = (ROOT / script).resolve()
    assert path.is_relative_to(ROOT), f"{what}: the repository does not carry {script}"
    assert path.is_file(), f"{what}: no such file {script}"
    argv = fill_placeholders(raw)
    if "/" in script:  # benchmarks/: flags parsed inside their main blocks
        unknown = [
            token.split("=", 1)[0]
            for token in argv
            if token.startswith("--") and token.split("=", 1)[0] not in source_flags(path)
        ]
        assert not unknown, f"{what}: {script} has no flag {', '.join(unknown)}"
        return
    if script == "benchmark.py":
        stderr = io.StringIO()
        try:
            with contextlib.redirect_stderr(stderr):
                args = benchmark.parse_args(argv)
        except SystemExit:
            pytest.fail(f"{what}: {shlex.join(argv)} does not parse:\n{stderr.getvalue()}")
        try:
            benchmark.check_args(args)
        except SystemExit as error:
            pytest.fail(f"{what}: {shlex.join(argv)}: {error}")
        for env_id in args.env_ids:
            assert_env_exists(env_id, what)
        for job in benchmark.plan(args)[:: max(1, len(args.seeds or [0] * args.num_seeds))]:
            check_script_command(job.script, job.command[1:], f"{what} plans {job.script}")
        return
    check_script_command(script, argv, what)


@pytest.mark.parametrize("item", documented("fragment"), ids=command_id)
def test_documented_flags_exist(item):
    # `dqn.py --learning-starts 50000` in a sentence: a command without its python, often
    # without all its values, so only its flags are checked.
    where, (script, *raw) = item
    path = ROOT / script
    if not path.is_file() or script in ("envs.py",):
        assert path.is_file(), f"{where}: no such file {script}"
        return
    flags = benchmark.script_flags(path) or set()
    unknown = [
        t.split("=", 1)[0] for t in raw if t.startswith("--") and t.split("=", 1)[0] not in flags
    ]
    assert not unknown, f"{where}: {script} has no flag {', '.join(unknown)}"


@pytest.mark.parametrize("item", documented("diff"), ids=command_id)
def test_documented_diffs_name_files_of_the_repository(item):
    where, (_, *files) = item
    missing = [name for name in files if name.endswith(".py") and not (ROOT / name).is_file()]
    assert not missing, f"{where}: no such file {', '.join(missing)}"


def quoted_diff_sizes() -> list[tuple[str, str, str, int]]:
    """(where, a, b, size) of the README's diff table rows and of prose such as
    "`diff a.py b.py` (203 changed lines"."""
    sizes = []
    for path in DOCS:
        where, text = path.relative_to(ROOT).as_posix(), path.read_text()
        for a, b, n in re.findall(r"^\| `(\S+\.py)` -> `(\S+\.py)` \| (\d+) \|", text, re.M):
            sizes.append((where, a, b, int(n)))
        for a, b, n in re.findall(r"`diff (\S+\.py) (\S+\.py)` \((\d+) changed lines", text):
            sizes.append((where, a, b, int(n)))
    return sizes


@pytest.mark.skipif(shutil.which("diff") is None, reason="needs the diff program")
@pytest.mark.parametrize("where, a, b, size", quoted_diff_sizes())
def test_quoted_diff_sizes_are_the_code(where, a, b, size):
    output = subprocess.run(["diff", a, b], cwd=ROOT, capture_output=True, text=True).stdout
    changed = sum(line[:1] in "<>" for line in output.splitlines() if line)
    assert changed == size, f"{where}: `diff {a} {b}` has {changed} changed lines, not {size}"


def test_the_readme_quotes_diff_sizes():
    assert len([s for s in quoted_diff_sizes() if s[0] == "README.md"]) >= 4


def anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces as hyphens."""
    headings = re.findall(
        r"^#+ (.+)$", re.sub(r"```.*?```", "", path.read_text(), flags=re.S), re.M
    )
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_links_between_the_pages_resolve(path):
    for target, anchor in re.findall(r"\]\(([^)\s#]*\.md|)(?:#([^)\s]+))?\)", path.read_text()):
        linked = (path.parent / target).resolve() if target else path
        assert linked.is_file(), f"{path.name}: link to {target}, which does not exist"
        if anchor:
            assert anchor in anchors(linked), f"{path.name}: no heading #{anchor} in {linked.name}"
