"""The jobs' shared command line, in the style of Drake's ``hardware_sim``.

A job's typed config starts from its defaults, then a YAML file (``--config``), then inline
YAML (``--config_text``), each loaded with ``yaml_load_typed`` so an unknown key or a value of
the wrong type is an error that names it. ``--output``, ``--workers`` and ``--quiet`` are the
everyday overrides.
"""

import argparse
import logging
from typing import TypeVar

from pydrake.common.yaml import yaml_load_typed

Config = TypeVar("Config")


def load_config(schema: type[Config], path: str | None = None, text: str | None = None) -> Config:
    """``schema``'s defaults overridden by the YAML file ``path``, then by the YAML ``text``."""
    config = schema()
    if path is not None:
        config = yaml_load_typed(schema=schema, filename=path, defaults=config)
    if text:
        config = yaml_load_typed(schema=schema, data=text, defaults=config)
    return config


def experiment_cli(argv: list[str] | None, description: str, schema: type[Config]):
    """Parses the shared options; returns ``(config, progress)`` and sets up logging.

    Args:
        argv: The arguments (default ``sys.argv[1:]``).
        description: The job's one-line description.
        schema: The job's config dataclass (with ``output_dir`` and ``workers`` fields).
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", help="YAML file overriding the default config")
    parser.add_argument("--config_text", help="inline YAML applied after --config")
    parser.add_argument("--output", help="output folder (overrides output_dir)")
    parser.add_argument("--workers", type=int, help="rollout processes (default: config)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = load_config(schema, args.config, args.config_text)
    if args.output:
        config.output_dir = args.output
    if args.workers:
        config.workers = args.workers
    return config, not args.quiet
