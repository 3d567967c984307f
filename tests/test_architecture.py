"""The house rules that import-linter does not state: no import circle anywhere, and the onboard
client flies a served policy in an environment without the heavy extras (torch, transformers, peft,
matplotlib, textual)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import grimp

from flightapp.serving.server import PerSessionServed, PolicyServer, ServerConfig

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "transformers", "peft", "matplotlib", "textual", "safetensors")


def import_cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each an import circle."""
    adjacent = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in sorted(graph.modules)}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in adjacent[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for module in adjacent:
        if module not in index:
            visit(module)
    return cycles


def test_no_module_imports_itself_round_a_circle() -> None:
    # every import counts, deferred ones in functions too: a circle through a lazy import is still one
    graph = grimp.build_graph("flightapp", "mission", "sim", exclude_type_checking_imports=True)
    assert import_cycles(graph) == []


def test_the_cycle_finder_sees_a_circle() -> None:
    graph = grimp.ImportGraph()
    for m in ("a", "a.x", "a.y", "a.z"):
        graph.add_module(m)
    graph.add_import(importer="a.x", imported="a.y")
    graph.add_import(importer="a.y", imported="a.x")
    graph.add_import(importer="a.y", imported="a.z")
    assert import_cycles(graph) == [["a.x", "a.y"]]


# A meta-path finder in the child refuses the heavy extras, as an install without them would.
BLOCKER = f"""
import sys
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {HEAVY!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (not installed in this test)", name=name)
        return None
sys.meta_path.insert(0, Refuse())
from flightapp.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


@contextmanager
def served(name: str) -> Iterator[int]:
    loop = asyncio.new_event_loop()
    server = PolicyServer(PerSessionServed(name), ServerConfig(port=0))
    ready = threading.Event()
    port: list[int] = []

    def run() -> None:
        asyncio.set_event_loop(loop)
        port.append(loop.run_until_complete(server.start()))
        ready.set()
        loop.run_forever()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(30)
    try:
        yield port[0]
    finally:
        asyncio.run_coroutine_threadsafe(server.close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)


def test_the_onboard_client_flies_a_served_policy_without_the_heavy_extras(tmp_path: Path) -> None:
    with served("baseline") as port:
        proc = subprocess.run(
            [sys.executable, "-c", BLOCKER, "mission", "land on the red truck", "--lockstep", "--json",
             "--policy", f"ws://127.0.0.1:{port}", "--log-dir", str(tmp_path)],
            capture_output=True, text=True, timeout=240, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    outcome = json.loads(proc.stdout)
    assert outcome["success"], outcome


def test_a_missing_extra_is_one_line_naming_it(tmp_path: Path) -> None:
    # the same child, asked for a local FreqNav, fails for want of torch: the refusal is real, and the
    # user is told which extra to install
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKER, "mission", "land on the red truck", "--lockstep", "--policy", "freqnav",
         "--log-dir", str(tmp_path)], capture_output=True, text=True, timeout=240, cwd=REPO)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr[-3000:]
    assert "needs torch" in proc.stderr and "flightapp[policy]" in proc.stderr
