"""Click options generated from :data:`btfdist.config.OPTIONS`: the type, range, choices, default and help of
every option come from the table, so the command line cannot drift from the config files and the API."""

from __future__ import annotations

import click

from ..config import OPTIONS

__all__ = ["MethodName", "option", "options"]


def _shown(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return " [on]" if value else ""
    return f" [{value}]"


def option(section: str, key: str, *flags: str, metavar: str | None = None, negatable: bool = False,
           type=None):
    """A click option for one key of :data:`btfdist.config.OPTIONS`.

    The option defaults to None ("not given"), so the configured layers decide; its help ends with the
    package default.

    Parameters
    ----------
    section, key : str
        The key (dashes).
    *flags : str
        The option's names (default ``--KEY``).
    metavar : str, optional
        How ``--help`` shows the value.
    negatable : bool, default False
        A boolean as ``--KEY/--no-KEY`` instead of a flag.
    type : click.ParamType, optional
        Instead of the type the table implies.

    Returns
    -------
    callable
        The decorator.
    """
    spec = OPTIONS[section][key]
    flags = flags or (f"--{key}",)
    kwargs = dict(default=None, help=spec.help + _shown(spec.default), metavar=metavar)
    if spec.kind is bool:
        if negatable:
            return click.option(f"{flags[0]}/--no-{flags[0][2:]}", key.replace("-", "_"), **kwargs)
        return click.option(*flags, key.replace("-", "_"), is_flag=True, **kwargs)
    if type is not None:
        kwargs["type"] = type
    elif spec.choices:
        kwargs["type"] = click.Choice(list(spec.choices))
    elif spec.kind is int:
        kwargs["type"] = click.IntRange(min=spec.minimum, min_open=spec.exclusive)
    elif spec.kind is float:   # its range is checked with the table's message (btfdist.config.validate)
        kwargs["type"] = click.FLOAT
    return click.option(*flags, key.replace("-", "_"), **kwargs)


def options(*decorators):
    """Apply option decorators in the order given (the first is listed first in ``--help``).

    Parameters
    ----------
    *decorators : callable

    Returns
    -------
    callable
    """
    def apply(func):
        for decorator in reversed(decorators):
            func = decorator(func)
        return func

    return apply


class MethodName(click.ParamType):
    """A registered method's name (:mod:`btfdist.methods`), looked up only when the option is used."""

    name = "method"

    def get_metavar(self, param, ctx=None):
        """How ``--help`` shows the value.

        Parameters
        ----------
        param : click.Parameter
        ctx : click.Context, optional

        Returns
        -------
        str
        """
        return "NAME"

    def convert(self, value, param, ctx):
        """``value`` if a method of that name is registered, else a usage error listing them.

        Parameters
        ----------
        value : str
        param : click.Parameter
        ctx : click.Context

        Returns
        -------
        str
        """
        from ..methods import registered

        known = registered()
        if value not in known:
            self.fail(f"{value!r} is not one of {', '.join(sorted(known))}", param, ctx)
        return value
