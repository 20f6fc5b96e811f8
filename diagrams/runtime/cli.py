"""The jobs' shared command line, in the style of Drake's ``hardware_sim``.

A job's typed config starts from its defaults, then a YAML file (``--config``; with
``--config_name`` one named entry of it, by default of the job's shipped scenarios in
``diagrams/scenarios/<job>.yaml``), then inline YAML (``--config_text``), each loaded with
``yaml_load_typed``, so an unknown key or a value of the wrong type is an error that names it.
``--output``, ``--workers``, ``--device`` and ``--quiet`` are the everyday overrides;
``--backend ray [--address ADDRESS]`` runs the workers as Ray actors
(``diagrams.runtime.backends``);
``--graphviz FILE`` writes the job's loop as Graphviz (and SVG where ``dot`` exists) and exits.
"""

import argparse
import contextlib
import dataclasses
import importlib.resources
import logging
from pathlib import Path
from typing import TypeVar

from pydrake.common.yaml import yaml_load_typed

from diagrams.runtime.backends import BACKENDS, make_backend, use_backend

Config = TypeVar("Config")

SCENARIOS = "scenarios"
"""Where the shipped named configs lie in the ``diagrams`` package (package data), one YAML file
per job."""


def scenarios_file(job: str) -> Path:
    """The shipped named configs of ``job`` (e.g. ``cartpole_state``): a file of the installed
    ``diagrams`` package, found through ``importlib.resources`` (from a wheel or a checkout).

    Raises:
        ValueError: No job of that name ships configs.
    """
    resource = importlib.resources.files("diagrams") / SCENARIOS / f"{job}.yaml"
    if not resource.is_file():
        raise ValueError(f"no shipped configs for job {job!r} ({resource} does not exist)")
    return Path(str(resource))


def scenario_names(job: str) -> list[str]:
    """The names of ``job``'s shipped configs (typed variants' tags are read as plain maps)."""
    return list(_plain_yaml(scenarios_file(job).read_text()))


def load_config(
    schema: type[Config],
    path: str | Path | None = None,
    name: str | None = None,
    text: str | None = None,
) -> Config:
    """``schema``'s defaults, overridden by the YAML file ``path`` (its entry ``name`` if
    given), then by the YAML ``text``.

    Raises:
        RuntimeError: An unknown key (Drake's loader names it).
        ValueError: A value of the wrong type, naming the field (``<Class>.<path> must be
            ...``).
    """
    config = schema()
    if path is not None:
        with _named_type_errors(schema, Path(path).read_text(), name):
            config = yaml_load_typed(
                schema=schema, filename=str(path), child_name=name, defaults=config
            )
    if text:
        with _named_type_errors(schema, text, None):
            config = yaml_load_typed(schema=schema, data=text, defaults=config)
    return config


def _plain_yaml(text: str):
    """``text`` parsed as plain maps and lists (typed variants' tags read as plain maps)."""
    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    _Loader.add_multi_constructor("!", lambda loader, _, node: loader.construct_mapping(node))
    return yaml.load(text, Loader=_Loader)


_KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _wrong_type(default, value) -> str | None:
    """What ``value`` should have been, if its type cannot stand for ``default``'s."""
    if dataclasses.is_dataclass(default):
        return None if isinstance(value, dict) else f"a map of {type(default).__name__} fields"
    if isinstance(default, bool):
        return None if isinstance(value, bool) else _KINDS[bool]
    if isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        return None if ok else _KINDS[int]
    if isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return None if ok else _KINDS[float]
    if isinstance(default, str):
        return None if isinstance(value, str) else _KINDS[str]
    if isinstance(default, list):
        if not isinstance(value, list):
            return "a list"
        if default and value and not isinstance(default[0], dict | list):
            kinds = [_wrong_type(default[0], item) for item in value]
            kind = next((k for k in kinds if k is not None), None)
            return None if kind is None else f"a list of {kind.split(' ', 1)[-1]}s"
    return None


def _first_wrong_type(default, data, path: str) -> str | None:
    """``"<path> must be <kind>, got <value>"`` for the first mistyped value in ``data``."""
    if not isinstance(data, dict):
        return None
    for key, value in data.items():
        if isinstance(default, dict):  # configs by name (the recovery's experts): any name
            current = default.get(key, next(iter(default.values()), None))
        else:
            current = getattr(default, str(key), None)
        if current is None:
            continue
        where = f"{path}.{key}"
        if isinstance(value, dict) and not isinstance(current, list | str | int | float):
            found = _first_wrong_type(current, value, where)
        else:
            kind = _wrong_type(current, value)
            found = None if kind is None else f"{where} must be {kind}, got {value!r}"
        if found:
            return found
    return None


@contextlib.contextmanager
def _named_type_errors(schema: type, text: str, name: str | None):
    """Re-raises a loader's type error as a ``ValueError`` naming the field."""
    try:
        yield
    except (ValueError, TypeError, RuntimeError, AttributeError, AssertionError) as error:
        data = _plain_yaml(text)
        if name is not None and isinstance(data, dict):
            data = data.get(name)
        found = _first_wrong_type(schema(), data, schema.__name__)
        if found is None:
            raise
        raise ValueError(found) from error


def experiment_cli(
    argv: list[str] | None, description: str, schema: type[Config], job: str, picture=None
):
    """Parses the shared options; returns ``(config, progress)`` and sets up logging (see
    ``parse_job_arguments``). With ``--graphviz`` it writes ``picture(config)``'s diagram and
    exits (see ``run_job``)."""
    config, args = parse_job_arguments(argv, description, schema, job)
    if args.graphviz:
        _write_picture(job, picture, config, args.graphviz)
        raise SystemExit(0)
    return config, not args.quiet


def _write_picture(job: str, picture, config, path: str) -> None:
    if picture is None:
        raise SystemExit(f"--graphviz: the {job} job has no loop diagram to draw")
    from diagrams.runtime.pictures import write_diagram_picture

    for written in write_diagram_picture(picture(config), path):
        print(f"wrote {written.resolve()}")


def parse_job_arguments(argv, description: str, schema: type[Config], job: str):
    """Parses the shared options; returns ``(config, arguments)`` and sets up logging.

    Args:
        argv: The arguments (default ``sys.argv[1:]``).
        description: The job's one-line description.
        schema: The job's config dataclass (with ``output_dir`` and ``workers`` fields).
        job: The job's name: its shipped scenarios are ``diagrams/scenarios/<job>.yaml``.
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--config", help="YAML file of overrides (of named configs with --config_name)"
    )
    parser.add_argument(
        "--config_name", help=f"a named config of --config (default file: {scenarios_file(job)})"
    )
    parser.add_argument("--config_text", help="inline YAML applied last")
    parser.add_argument("--output", help="output folder (overrides output_dir)")
    parser.add_argument("--workers", type=int, help="rollout processes (default: config)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--device",
        help="where the job's networks train: auto (CUDA where present, else the CPU), cpu, "
        "cuda or cuda:N (default: config's training_device; jobs that have one)",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="process",
        help="where the workers run: local processes (default) or Ray actors",
    )
    parser.add_argument(
        "--address",
        help="with --backend ray: the cluster's address (e.g. auto, ray://head:10001; "
        "default: a local Ray instance)",
    )
    parser.add_argument(
        "--graphviz",
        metavar="FILE",
        help="write the job's loop diagram as Graphviz to FILE (and FILE.svg where dot exists) "
        "and exit",
    )
    args = parser.parse_args(argv)
    if args.address and args.backend != "ray":
        parser.error("--address needs --backend ray")
    use_backend(make_backend(args.backend, args.address))
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    path = args.config
    if path is None and args.config_name is not None:
        path = scenarios_file(job)
    config = load_config(schema, path, args.config_name, args.config_text)
    if args.output:
        config.output_dir = args.output
    if args.workers:
        config.workers = args.workers
    if args.device is not None:
        if not hasattr(config, "training_device"):
            parser.error(f"--device: the {job} job has no training_device (it trains on the CPU)")
        config.training_device = args.device
    return config, args


def run_job(
    argv, description: str, schema: type[Config], job: str, run, summary, picture=None
) -> dict:
    """A job's ``main``: parse the command line, ``run(config, progress)``, print ``summary``'s
    lines, the wall time and where the outputs went; returns the metrics.

    ``picture(config)`` builds the job's loop ``Diagram`` for ``--graphviz`` (the job then
    writes it and does not run); a job without one refuses the option.
    """
    config, args = parse_job_arguments(argv, description, schema, job)
    progress, graphviz = not args.quiet, args.graphviz
    if graphviz:
        _write_picture(job, picture, config, graphviz)
        return {}
    metrics = run(config, progress=progress)
    for line in summary(metrics):
        print(line)
    print(f"wall time {metrics['timings']['wall_seconds']:.0f} s")
    print(f"outputs written to {Path(config.output_dir).resolve()}")
    return metrics


def arms_summary(label: str, scenario: dict) -> str:
    """One line: the learned threshold's success and share against the two pure arms."""
    arms = scenario["arms"]
    return (
        f"{label}learned threshold {scenario['learned_threshold']:.4g},"
        f" success {arms['learned']['success_rate']:.2f},"
        f" learner share {arms['learned']['learner_share']:.3f}"
        f" (learner only {arms['learner_only']['success_rate']:.2f},"
        f" expert only {arms['expert_only']['success_rate']:.2f})"
    )
