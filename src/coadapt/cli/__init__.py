"""The ``coadapt`` command line. Each command group lives in its own module and registers itself.

Bad input raises :class:`coadapt.errors.UserError` and a run that fails raises
:class:`coadapt.errors.RunError`; :func:`main` prints the one-line message to stderr, with no
traceback, and exits with status 2 for the user's error, 1 for the run's.

The command modules import what a command runs inside its function, on purpose: ``coadapt
--help`` and every command start without the JAX layers, and :func:`main` sets up JAX's
compile cache before anything imports JAX.
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable
from typing import Any

import typer

try:  # typer >= 0.2x runs on its own copy of click
    from typer import _click as typer_click
except ImportError:  # older typer runs on click itself
    import click as typer_click  # type: ignore[no-redef]

from coadapt.errors import (
    EXIT_RUN_ERROR,
    EXIT_USER_ERROR,
    CoadaptError,
    RunError,
    UserError,
    os_error_message,
)

app = typer.Typer(
    name="coadapt",
    help="Collaborative Adaptation: resilient cooperative multi-agent RL (IQL, VDN, QMIX, CA-*).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _print_version(value: bool) -> None:
    if value:
        from importlib import metadata

        typer.echo(f"coadapt {metadata.version('coadapt')}")
        raise typer.Exit()


@app.callback()
def _options(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print the version."
    ),
) -> None:
    """Collaborative Adaptation: resilient cooperative multi-agent RL (IQL, VDN, QMIX, CA-*)."""


def _register() -> None:
    from coadapt.cli import cache_cmd, env_cmd, reproduce_cmd, sweep_cmd, train_cmd

    for module in (env_cmd, train_cmd, reproduce_cmd, sweep_cmd, cache_cmd):
        module.register(app)


_register()


def build_command() -> Any:
    """The click command tree :func:`main` runs: typer's, with no value metavar on a flag
    (typer 0.2x shows ``--resume <bool>`` as if it took a value; click shows none)."""
    command = typer.main.get_command(app)
    _hide_flag_metavars(command)
    return command


def _hide_flag_metavars(command: Any) -> None:
    for param in command.params:
        if getattr(param, "is_flag", False):
            param.metavar = ""
    make_help_option = command.get_help_option  # click makes --help per context

    def help_option(ctx: Any) -> Any:
        option = make_help_option(ctx)
        if option is not None:
            option.metavar = ""
        return option

    command.get_help_option = help_option
    for sub in getattr(command, "commands", {}).values():
        _hide_flag_metavars(sub)


def fail(message: str, status: int = EXIT_USER_ERROR) -> None:
    """Print one line to stderr and exit with ``status``, 2 (the user's error) unless told (a
    line break in what the user gave, say a path or an address, is shown escaped, so the
    message stays one line)."""
    one_line = message.replace("\r", "\\r").replace("\n", "\\n")
    typer.echo(f"coadapt: error: {one_line}", err=True)
    raise SystemExit(status)


#: JAX's variables that a run commonly sets, each read here as JAX reads it (``None``: any
#: text; a backend JAX_PLATFORMS lacks is refused at the first JAX op, below).
_TRUTH = ("y", "yes", "t", "true", "on", "1", "n", "no", "f", "false", "off", "0")
_JAX_READERS: dict[str, Callable[[str], object] | None] = {
    "JAX_PLATFORMS": None,
    "JAX_COMPILATION_CACHE_DIR": None,
    "JAX_COMPILATION_CACHE_MAX_SIZE": int,
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": float,
    "JAX_ENABLE_X64": lambda text: _TRUTH.index(text.lower()),
}


def check_jax_environment(user_set: list[str]) -> None:
    """JAX reads its ``JAX_*`` environment variables as it is imported, and refuses a bad one
    with a ``ValueError`` wherever that first import happens (inside a config check, it would
    read as that key's error). So the variables the user set (``user_set``: not those
    :func:`jax_cache.enable` sets) are checked here, and named: the common ones read as JAX
    reads them, any other by importing JAX now. (Importing JAX costs a command that needs none,
    ``--help``, a second.)"""
    bad: tuple[str, str] | None = None
    for name in user_set:
        reader = _JAX_READERS.get(name, _import_jax)
        try:
            if reader is not None:
                reader(os.environ[name])
        except ValueError as exc:
            bad = (name, os.environ[name]) if reader is not _import_jax else _jax_flag(exc)
            break
    if bad is not None:
        name, value = bad
        raise UserError(
            f"the environment variable {name}={value!r} is not a value JAX takes; fix it or "
            "unset it"
        )


def _import_jax(_: str) -> None:
    if "jax" not in sys.modules:
        import jax  # noqa: F401


def _jax_flag(exc: ValueError) -> tuple[str, str]:
    """The variable and value in JAX's own refusal (its two forms: a typed flag's, a
    boolean's)."""
    flag = re.search(r'Invalid value "(.*)" for JAX flag (\w+)', str(exc))
    truth = re.search(r"invalid truth value '(.*)' for environment '(\w+)'", str(exc))
    found = flag or truth
    if found is None:
        raise UserError(f"JAX refused its environment ({exc}); fix or unset it") from None
    value, name = found.groups()
    return name.upper(), value


def main() -> None:
    from coadapt.cli import interrupts
    from coadapt.runtime import jax_cache

    interrupts.install()
    try:
        user_set = [name for name in os.environ if name.startswith("JAX_")]
        jax_cache.enable()  # before JAX is imported: this process and its workers use it
        check_jax_environment(user_set)
        # Not typer's standalone mode, so that its usage errors get this module's one line,
        # not a boxed panel; ``Exit`` (``--help``, a command's own status) comes back as a code.
        status = build_command()(prog_name="coadapt", standalone_mode=False)
    except typer_click.exceptions.UsageError as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare command: its help, as typer
            if exc.format_message().strip():  # rich has printed it already; plain text not
                exc.show()
            sys.exit(exc.exit_code)
        fail(usage_message(exc))
    except typer_click.exceptions.ClickException as exc:
        fail(exc.format_message())
    except typer.Abort:
        # typer turns an EOFError (an input or a pipe that closed early) into Abort.
        fail("aborted (an input ended early or a prompt was interrupted); rerun the command")
    except RunError as exc:
        fail(str(exc), EXIT_RUN_ERROR)
    except CoadaptError as exc:  # a UserError
        fail(str(exc))
    except RuntimeError as exc:
        # JAX_PLATFORMS naming a backend this machine lacks surfaces at the first JAX op.
        if "Unable to initialize backend" not in str(exc):
            raise
        fail(f"{str(exc).splitlines()[0]}; set JAX_PLATFORMS to cpu, or unset it")
    except (OSError, UnicodeError) as exc:
        # Whatever the file system refuses (a read-only --out, a path below a file, a name too
        # long, a binary file read as text): one line, never a traceback.
        fail(os_error_message(exc))
    except ImportError as exc:
        # Ctrl-C while a C extension (numpy's, say) is being imported comes back as an
        # ImportError raised from the KeyboardInterrupt.
        if not interrupts.caused_by_an_interrupt(exc):
            raise
        status = 130
    except KeyboardInterrupt:
        status = 130  # outside a command (typer turns one inside into Exit(130))
    finally:
        interrupts.uninstall()
    if status == 130:
        typer.echo(f"coadapt: interrupted; {INTERRUPTED_FIX}", err=True)
    # ``Exit(code)`` comes back as its code; a command returns None.
    sys.exit(status if isinstance(status, int) and not isinstance(status, bool) else 0)


#: What Ctrl-C leaves: every file whole (atomic writes), the run's checkpoints up to its last
#: chunk.
INTERRUPTED_FIX = "a run or sweep continues from its checkpoints with --resume"


def usage_message(exc: typer_click.exceptions.UsageError) -> str:
    """A usage error as one line: click's message (its lines joined), then where the usage is."""
    lines = exc.format_message().replace("Value error, ", "").splitlines()
    message = "; ".join(line.strip() for line in lines if line.strip())
    command = exc.ctx.command_path if exc.ctx is not None else "coadapt"
    return f"{message.rstrip('.')}; see '{command} --help'"


if __name__ == "__main__":
    main()
