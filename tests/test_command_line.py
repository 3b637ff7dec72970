"""The recipes' command line (issue 42): an unknown key as users type it (``foo=1``) is the
schema's refusal (status 2, the close matches, where the keys are listed, nothing made), and
``--help`` is written from the schema."""

from __future__ import annotations

import shlex

import pytest
from omegaconf import OmegaConf

from traced_rl.curriculum.config import PRESET_SUMMARIES, PRESETS
from traced_rl.curriculum.loop import ALGORITHMS
from traced_rl.train.bipedal import BIPEDAL_SCHEMA
from traced_rl.train.command_line import recipe_help, unknown_keys
from traced_rl.train.maze import MAZE_SCHEMA
from traced_rl.train.schema import Key, Schema, flatten

from .recipes import RECIPES, assert_fails_before_any_work, recipe_config, recipe_exit_here

TOP = ("algo, preset, updates, seed, device, threads, resume, time_limit_minutes, precision, loss, optim, "
       "level_buffer, scores, novelty, eval, logger, checkpoint, env, collector, agent, sfl, paired, add")
COLLECTOR = "(the keys of collector are num_envs, rollout_length, fused)"
SCHEMAS = {"traced_maze": MAZE_SCHEMA, "traced_bipedal": BIPEDAL_SCHEMA}


# ----------------------------------------------------------------------------- unknown keys
@pytest.mark.parametrize("key,message", [
    ("foo", f"foo: unknown key (the top-level keys are {TOP})"),
    ("collector.foo", f"collector.foo: unknown key {COLLECTOR}"),
    ("collector.num_env", f"collector.num_env: unknown key; did you mean collector.num_envs? {COLLECTOR}"),
    # a typo in the group's name: the key it meant, when that exists
    ("colector.num_envs", f"colector.num_envs: unknown key; did you mean collector.num_envs? (the top-level keys "
                          f"are {TOP})"),
    # a key of another group: where it lives
    ("num_envs", f"num_envs: unknown key; did you mean collector.num_envs? (the top-level keys are {TOP})"),
    ("lr", f"lr: unknown key; did you mean optim.lr or paired.lr? (the top-level keys are {TOP})"),
    ("updates.x", "updates.x: unknown key (updates is a key, not a group of keys)"),
    ("env.workers", "env.workers: unknown key (the keys of env are size, max_steps, view_size, max_walls, num_edits, "
                    "randomize_start_dir, clutter_draw)"),  # BipedalWalker's, not the maze's
])
def test_an_unknown_key_names_its_close_matches_and_the_keys_of_its_group(key, message):
    assert MAZE_SCHEMA.unknown(key) == message
    group = key.split(".")[0]
    if "." in key and isinstance(MAZE_SCHEMA.keys.get(group), dict):  # the same text from the check (+key=1)
        cfg = recipe_config("traced_maze")
        cfg[group][key.split(".")[1]] = 1
        assert MAZE_SCHEMA.check(cfg) == [message]


def test_known_keys_groups_and_list_items_are_not_unknown():
    for key in ("algo", "collector", "collector.num_envs", "agent.heads", "agent.heads.0", *MAZE_SCHEMA.flat()):
        assert MAZE_SCHEMA.unknown(key) is None, key
    assert BIPEDAL_SCHEMA.unknown("env.workers") is None
    assert MAZE_SCHEMA.unknown("agent.hidden_size.0") == ("agent.hidden_size.0: unknown key (agent.hidden_size is a "
                                                          "key, not a group of keys)")  # an int has no items


def test_unknown_keys_reads_the_command_line_as_hydra_does():
    assert [p.split(":")[0] for p in unknown_keys(MAZE_SCHEMA, ["foo=1", "+bar=2", "++baz=3", "~qux", "algo=accel",
                                                                 "collector.fuzed=false"])] == \
        ["foo", "bar", "baz", "qux", "collector.fuzed"]
    # sweeps and flags: the keys are what counts
    assert [p.split(":")[0] for p in unknown_keys(MAZE_SCHEMA, ["-m", "algo=dr,plr", "seed=range(3)", "sedd=0,1",
                                                                 "--cfg", "job"])] == ["sedd"]
    # Hydra's own keys and groups, a list item, a whole group: not the schema's to refuse
    assert unknown_keys(MAZE_SCHEMA, ["hydra.run.dir=x", "hydra/launcher=traced_local", "agent.heads.0=8",
                                      "+hydra.launcher.ray.init.num_cpus=2", "eval={interval:5}", "--help"]) == []
    # another config, or a line Hydra cannot parse: Hydra's to report
    assert unknown_keys(MAZE_SCHEMA, ["--config-name", "other", "foo=1"]) == []
    assert unknown_keys(MAZE_SCHEMA, ["foo=[1"]) == []


@pytest.mark.parametrize("override,message", [
    ("foo=1", f"  foo: unknown key (the top-level keys are {TOP})\n"),
    ("collector.num_env=1", f"  collector.num_env: unknown key; did you mean collector.num_envs? {COLLECTOR}\n"),
    ("+foo=1", f"  foo: unknown key (the top-level keys are {TOP})\n"),  # as before: the schema's message
])
def test_an_unknown_key_as_typed_exits_2_naming_it_and_where_the_keys_are(override, message, tmp_path):
    assert_fails_before_any_work("traced_maze", override, run_dir=tmp_path / "bad",
                                 message=f"error: bad config (1 problem):\n{message}every key, its default and what it "
                                         "allows: python ")
    assert_fails_before_any_work("traced_maze", override, run_dir=tmp_path / "bad", message="traced_maze.py --help\n")


def test_an_unknown_key_in_a_sweep_makes_no_sweep_dir(tmp_path):
    code, err = recipe_exit_here("traced_maze", "-m", "algo=dr,plr", "foo=1", f"hydra.sweep.dir={tmp_path / 'sw'}")
    assert code == 2 and "  foo: unknown key" in err, err[-2000:]
    assert list(tmp_path.iterdir()) == []


def test_the_config_check_names_where_the_keys_are_for_a_key_that_gets_past_the_command_line(capsys):
    """``CheckConfig`` (the Hydra callback) refuses what the command line's check cannot see."""
    from hydra import compose, initialize_config_dir

    from traced_rl.train.launch import CheckConfig

    with initialize_config_dir(str(RECIPES / "config"), version_base=None):
        cfg = compose("traced_maze", overrides=["+collector.num_env=4"], return_hydra_config=True)
    with pytest.raises(SystemExit) as exit_:
        CheckConfig("traced_rl.train.maze:MAZE_SCHEMA").on_run_start(cfg)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"  collector.num_env: unknown key; did you mean collector.num_envs? {COLLECTOR}\n" in err
    assert "every key, its default and what it allows: python " in err


# ----------------------------------------------------------------------------- --help
def toy_schema() -> Schema:
    return Schema("toy", {"algo": Key(str, choices=("dr", "traced"), hint="no others here"),
                          "preset": Key(str, choices=("paper",)), "updates": Key(int, min=1),
                          "loss": {"gamma": Key(float, min=0, max=1, min_open=True),
                                   "heads": Key(list, item=Key(int, min=1), null="the preset decides")}})


def test_the_help_page_of_a_small_schema():
    cfg = {"algo": "dr", "preset": "paper", "updates": 10, "loss": {"gamma": 0.99, "heads": None}}
    text = recipe_help(toy_schema(), cfg, command="python toy.py", about="Toy: trains nothing.",
                       examples="python toy.py updates=3   # three\n\npython toy.py algo=traced\n",
                       yaml="toy.yaml", launchers=["a", "b"])
    dr, traced = ALGORITHMS["dr"].summary, ALGORITHMS["traced"].summary
    assert text.splitlines() == [
        "Toy: trains nothing.",
        "",
        "usage: python toy.py [key=value ...]          one run (runs/<algo>_seed<seed>_<time>)",
        "       python toy.py -m key=a,b [key=value ...]   a sweep, one run dir per job (docs/scaling.md)",
        "",
        "algorithms (algo=):",
        f"  dr      {dr}",
        f"  traced  {traced}",
        "  plr, accel, accel_atpl, traced_no_atpl, accel_cenie, sfl, paired, add: not in this recipe; no others here",
        "",
        "presets (preset=):",
        f"  paper   {PRESET_SUMMARIES['paper']}",
        "",
        "keys (key=value; the comments of toy.yaml say more):",
        "  key         type              default  allowed",
        "  algo        str               dr       one of 'dr', 'traced' (no others here)",
        "  preset      str               paper    one of 'paper'",
        "  updates     int               10       an int >= 1",
        "",
        "  loss.gamma  float             0.99     a number > 0 and <= 1",
        "  loss.heads  list[int] | null  null     a list, each item an int >= 1, or null (the preset decides)",
        "",
        "examples:",
        "  python toy.py updates=3   # three",
        "  python toy.py algo=traced",
        "",
        "Hydra: --cfg job prints the composed config, --hydra-help Hydra's own flags; -m hydra/launcher=a | b runs a",
        "       sweep's jobs elsewhere (docs/scaling.md)",
    ]


def columns(page: str) -> dict[str, tuple[str, str, str]]:
    """The keys table of a help page: ``{key: (type, default, allowed)}`` (wrapped allowed text joined)."""
    lines = page.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("  key ") and line.endswith("allowed"))
    head = lines[start]
    at_type, at_default, at_allowed = head.index("type"), head.index("default"), head.index("allowed")
    rows: dict[str, list[str]] = {}
    key = None
    for line in lines[start + 1:]:
        if line.startswith("examples:"):
            break
        if not line.strip():
            continue
        if line[2] != " ":  # a key's first line
            key = line[2:at_type].strip()
            rows[key] = [line[at_type:at_default].strip(), line[at_default:at_allowed].strip(), line[at_allowed:]]
        else:
            rows[key][2] += " " + line.strip()
    return {k: (t, d, a.strip()) for k, (t, d, a) in rows.items()}


def typed(value) -> str:
    """A YAML default as one types it on the command line."""
    if isinstance(value, bool) or value is None:
        return {True: "true", False: "false", None: "null"}[value]
    return f"[{', '.join(map(str, value))}]" if isinstance(value, list) else str(value)


# the maze's page with two overrides: the defaults column shows the command line's values
@pytest.mark.parametrize("name,overrides", [("traced_maze", ("algo=accel", "collector.num_envs=8")),
                                            ("traced_bipedal", ())])
def test_help_lists_the_schemas_algorithms_presets_and_every_key_with_its_default(name, overrides, capsys):
    """Hydra's --help, its template the schema's page (most of the seconds it takes: Hydra lists
    every config group of its own for a help page, used or not)."""
    schema = SCHEMAS[name]
    code, err = recipe_exit_here(name, *overrides, "--help")
    page = capsys.readouterr().out
    assert code in (None, 0), err[-2000:]
    lines = page.splitlines()
    assert lines[0].startswith(f"{name}: TRACED and its baselines on ")
    allowed = schema.key("algo").choices
    for algo in allowed:  # one line each, as the loop's spec says it
        assert any(line.split(maxsplit=1) == [algo, ALGORITHMS[algo].summary] for line in lines), algo
    expected = list(ALGORITHMS) if name == "traced_maze" else [a for a in ALGORITHMS if a not in ("sfl", "paired")]
    assert list(allowed) == expected
    if name == "traced_bipedal":
        assert "  sfl, paired: not in this recipe; sfl: maze only for now" in page
    for preset in PRESETS:
        assert any(line.split(maxsplit=1) == [preset, PRESET_SUMMARIES[preset]] for line in lines), preset
    table = columns(page)
    defaults = flatten(recipe_config(name, *overrides))
    assert list(table) == list(defaults)  # every key, in the YAML's order
    for key, (kind, default, text) in table.items():
        rule = schema.key(key)
        assert default == typed(defaults[key]), (key, default, defaults[key])
        assert text == rule.allowed() + (f" ({rule.hint})" if rule.hint else ""), key
        assert kind.split(" | ")[0] in ("int", "float", "bool", "str", "list[int]", "list[str]"), (key, kind)
    assert table["updates"] == ("int", "10000", "an int >= 1 (PPO updates to train up to; to evaluate a run use "
                                                 "python -m traced_rl.eval)")
    assert table["resume"] == ("str | null", "null", "a string, or null (a new run)")
    assert table["scores.atpl_background"] == ("bool | str", "process", "one of false, 'thread', 'process'")
    assert "\nexamples:\n  python recipes/" in page and "Hydra: --cfg job" in page
    if overrides:
        assert table["algo"][1] == "accel" and table["collector.num_envs"][1] == "8"


@pytest.mark.parametrize("name", ["traced_maze", "traced_bipedal"])
def test_the_help_examples_are_command_lines_the_schema_accepts(name):
    from hydra._internal.utils import get_args_parser
    from hydra.core.override_parser.overrides_parser import OverridesParser

    schema = SCHEMAS[name]
    footer = OmegaConf.load(RECIPES / "config" / f"{name}.yaml").hydra.help.footer
    examples = [shlex.split(line, comments=True) for line in footer.splitlines() if line.strip()]
    assert len(examples) == 5 and all(e[:2] == ["python", f"recipes/{name}.py"] for e in examples)
    for example in examples:
        args = get_args_parser().parse_args(example[2:])
        assert unknown_keys(schema, example[2:]) == [], example
        ours = []
        for o in OverridesParser.create().parse_overrides(args.overrides):
            if o.key_or_group.startswith("hydra"):
                continue
            values = list(o.sweep_iterator()) if o.is_sweep_override() else [o.value()]
            assert all(schema.key(o.key_or_group).problem(v) is None for v in values), example
            ours.append(o.input_line)
        if not args.multirun:  # the whole config passes, cross-key rules too
            assert schema.check(recipe_config(name, *ours)) == [], example


def test_the_algorithm_lists_in_the_configs_and_docs_are_what_each_recipe_accepts():
    import re

    root = RECIPES.parent
    maze, bipedal = list(MAZE_SCHEMA.key("algo").choices), list(BIPEDAL_SCHEMA.key("algo").choices)
    expected = {"recipes/config/traced_maze.yaml": [maze], "recipes/config/traced_bipedal.yaml": [bipedal],
                "README.md": [maze], "recipes/README.md": [maze, bipedal], "docs/bipedal.md": [bipedal]}
    for path, lists in expected.items():
        text = " ".join((root / path).read_text().split())  # a list may wrap onto the next line
        assert [m.split(" | ") for m in re.findall(r"\bdr(?: \| [a-z_]+)+", text)] == lists, path
