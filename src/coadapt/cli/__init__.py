"""The ``coadapt`` command line. Each command group lives in its own module and registers itself.

Bad input raises :class:`coadapt.errors.CoadaptError`; :func:`main` prints its one-line message
to stderr and exits with status 2, with no traceback.
"""

from __future__ import annotations

import sys

import typer

from coadapt.errors import CoadaptError, os_error_message

app = typer.Typer(
    name="coadapt",
    help="Collaborative Adaptation: resilient cooperative multi-agent RL (IQL, VDN, QMIX, CA-*).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _register() -> None:
    from coadapt.cli import cache_cmd, env_cmd, reproduce_cmd, sweep_cmd, train_cmd

    for module in (env_cmd, train_cmd, reproduce_cmd, sweep_cmd, cache_cmd):
        module.register(app)


_register()


def fail(message: str) -> None:
    """Print one line to stderr and exit 2."""
    typer.echo(f"coadapt: error: {message}", err=True)
    raise SystemExit(2)


def main() -> None:
    from coadapt.experiment import jax_cache

    jax_cache.enable()  # before JAX is imported: this process and its workers use the cache
    try:
        app()
    except CoadaptError as exc:
        fail(str(exc))
    except (OSError, UnicodeError) as exc:
        # Whatever the file system refuses (a read-only --out, a path below a file, a name too
        # long, a binary file read as text): one line, never a traceback.
        fail(os_error_message(exc))
    except KeyboardInterrupt:
        typer.echo("coadapt: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
