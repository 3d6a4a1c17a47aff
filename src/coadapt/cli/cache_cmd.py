"""``coadapt cache info|clear``: JAX's persistent compilation cache (see ``experiment.jax_cache``).

Each command imports what it runs inside its function (start-up time; see ``coadapt.cli``).
"""

from __future__ import annotations

import typer

from coadapt.errors import UserError

cache_app = typer.Typer(
    help="The compiled-program cache that lets a repeated run skip its compiles.",
    no_args_is_help=True,
)


@cache_app.command("info")
def info() -> None:
    """Where the cache is, and how many compiled programs it holds."""
    from coadapt.runtime import jax_cache

    folder = jax_cache.cache_dir()
    if folder is None:
        typer.echo(f"compile cache: off ({jax_cache.ENV}=off)")
        return
    if not folder.exists() and jax_cache.creatable(folder):
        typer.echo(f"compile cache: {folder}: 0 compiled programs (made at the first compile)")
        return
    if not folder.is_dir():
        typer.echo(f"compile cache: {_unusable(folder)}")
        return
    entries, size = jax_cache.usage(folder)
    typer.echo(
        f"compile cache: {folder}: {entries} compiled programs, {size / 2**20:.1f} MiB "
        f"({jax_cache.bound()})"
    )


@cache_app.command("clear")
def clear() -> None:
    """Remove every compiled program from the cache (the next run compiles again)."""
    from coadapt.runtime import jax_cache

    folder = jax_cache.cache_dir()
    if folder is None:
        typer.echo(f"compile cache: off ({jax_cache.ENV}=off); nothing to clear")
        return
    if not folder.exists() and jax_cache.creatable(folder):
        typer.echo(f"compile cache: {folder} does not exist yet; nothing to clear")
        return
    if not folder.is_dir():
        raise UserError(f"nothing to clear: {_unusable(folder)}")
    removed = jax_cache.clear(folder)
    typer.echo(f"compile cache: removed {removed} compiled programs from {folder}")


def _unusable(folder: object) -> str:
    # JAX could not make it (a path below a file, no permission): runs go without.
    from coadapt.runtime import jax_cache

    return (
        f"{folder} is not a folder this process can use, so runs compile every time; set "
        f"{jax_cache.ENV} to a writable folder (or to off)"
    )


def register(app: typer.Typer) -> None:
    app.add_typer(cache_app, name="cache")
