"""The curriculum registry and contract (curriculum/base.py, curriculum/registry.py): a method of
the test's own, registered here, trains through make_train; the import graph has no cycle."""
import ast
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import gacl_jax as gj
from gacl_jax import ConfigError
from gacl_jax.curriculum import base, registry
from gacl_jax.train import check_hparams

PACKAGE = pathlib.Path(gj.__file__).parent


@struct.dataclass
class Step:
    count: jax.Array


class FirstTaskCurriculum:
    """Every slot runs reference task 0; the student's policy learns from none of them (its
    critic from all); from the second outer step on it reports itself non-finite."""

    needs_antagonist = False

    def __init__(self, reference, num_slots):
        self.reference, self.num_slots = reference, num_slots

    def init(self, key):
        return Step(jnp.int32(0))

    def propose(self, state, key):
        tasks = base.take(self.reference, jnp.zeros(self.num_slots, jnp.int32))
        return tasks, base.Proposal(grounded=jnp.ones(self.num_slots, bool),
                                    student_mask=jnp.zeros(self.num_slots, bool))

    def observe(self, state, proposal, results, key):
        metrics = {"first_task/return": jnp.mean(results.student_return_norm),
                   base.NONFINITE_METRIC: (state.count >= 1).astype(jnp.float32)}
        return Step(state.count + 1), metrics


FIRST_TASK = base.Method("first_task", lambda cfg, domain, vae_params, verbose:
                         FirstTaskCurriculum(domain.reference, cfg.num_envs))


@pytest.fixture
def first_task(monkeypatch):
    """FIRST_TASK registered for the test only."""
    monkeypatch.setattr(registry, "_METHODS", dict(registry._METHODS))
    return registry.register(FIRST_TASK)


def test_a_method_is_a_valid_config_method_once_registered(monkeypatch):
    with pytest.raises(ConfigError, match="method: must be one of"):
        gj.Config(method="first_task")
    monkeypatch.setattr(registry, "_METHODS", dict(registry._METHODS))
    assert registry.register(FIRST_TASK) is FIRST_TASK and registry.get("first_task") is FIRST_TASK
    assert gj.Config(method="first_task").method == "first_task"
    assert registry.names()[:len(gj.config.METHODS)] == gj.config.METHODS
    with pytest.raises(ConfigError, match="registered already"):
        registry.register(FIRST_TASK)
    with pytest.raises(ConfigError, match="identifier"):
        registry.register(base.Method("first task", FIRST_TASK.build))


def test_only_methods_that_ground_sweep_epsilon(first_task):
    cfg = gj.Config.preset("nav", "tiny", method="first_task")
    with pytest.raises(ConfigError, match="never grounds.*gacl, gacl_no_task, gacl_no_performance, gacl_plr"):
        check_hparams(cfg, {"curriculum.epsilon": [0.1]})
    assert [m for m in registry.names() if registry.get(m).grounds] == [
        "gacl", "gacl_no_task", "gacl_no_performance", "gacl_plr"]


def test_a_registered_method_trains_through_make_train(first_task):
    import toy_domain  # noqa: F401  (registers the "toy" domain: a cheap program, the same train loop)

    cfg = gj.Config.preset("toy", "tiny", method="first_task", num_outer_steps=2, reference_size=4)
    train = gj.make_train(cfg)
    state = train.init(jax.random.PRNGKey(0))
    out = jax.jit(train)(jax.random.PRNGKey(0))
    metrics = jax.tree.map(np.asarray, out.metrics)
    # its own metric, its proposal's grounded flags, its non-finite report folded into the run's
    assert metrics["first_task/return"].shape == (2,) and np.isfinite(metrics["first_task/return"]).all()
    np.testing.assert_array_equal(metrics["grounded_share"], [1.0, 1.0])
    np.testing.assert_array_equal(metrics["nonfinite"], [0.0, 1.0])
    assert float(out.state.nonfinite) == 1.0 and int(out.state.curriculum.count) == 2
    # student_mask all False: the actor never moves, the critic does
    before, after = state.student.params["params"], out.state.student.params["params"]
    assert all(np.array_equal(before[k]["kernel"], after[k]["kernel"]) for k in before if k.startswith("actor"))
    assert not any(np.array_equal(before[k]["kernel"], after[k]["kernel"]) for k in before if k.startswith("critic"))
    # every slot ran reference task 0
    np.testing.assert_array_equal(np.asarray(out.state.snapshot.goal),
                                  np.broadcast_to(np.asarray(train.reference.goal[0]), out.state.snapshot.goal.shape))


def _imports(path: pathlib.Path, module: str, modules: set[str]) -> set[str]:
    """The package modules `module` imports anywhere in its file (function-local and
    TYPE_CHECKING imports too: a cycle through them is a cycle all the same)."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            parent = node.module or ""
            if node.level:
                stem = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1])
                parent = f"{stem}.{parent}" if parent else stem
            # `from pkg import mod` imports the submodule pkg.mod; `from mod import name`, mod
            found |= {f"{parent}.{a.name}" if f"{parent}.{a.name}" in modules else parent for a in node.names}
    return {m for m in found if m in modules and m != module}


def test_the_package_has_no_import_cycle():
    files = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {m: _imports(p, m, set(files)) for m, p in files.items()}
    assert "gacl_jax.agents.ppo" in graph["gacl_jax.curriculum.teacher"]  # the graph is read at all

    def cycle_from(start):
        stack, on_path, done = [(start, iter(graph[start]))], [start], set()
        while stack:
            node, rest = stack[-1]
            nxt = next(rest, None)
            if nxt is None:
                stack.pop()
                on_path.pop()
                done.add(node)
            elif nxt in on_path:
                return on_path[on_path.index(nxt):] + [nxt]
            elif nxt not in done:
                stack.append((nxt, iter(graph[nxt])))
                on_path.append(nxt)
        return None

    cycles = [c for c in map(cycle_from, sorted(graph)) if c]
    assert not cycles, " -> ".join(cycles[0])
