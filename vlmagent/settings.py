"""Settings declared once: config dataclasses -> command-line options.

A setting lives in exactly one place, a field of a config dataclass (``PPOConfig``,
``VLMConfig``, ``CNNConfig``, ``EnvConfig``): its name, type, default, and its help (the
attribute docstring under the field). The CLI's options are generated from those fields,
as CleanRL's ``Args`` + tyro and TRL's ``HfArgumentParser`` do, so a new field becomes an
option with no second edit. Field metadata (:func:`cli`) only says how a field is spelled
on the command line when the default spelling (``--field-name``, ``--flag/--no-flag``)
is not the one users know.

A config may be composed of section dataclasses by inheritance (``PPOConfig``): the
fields stay flat, each field's help is read from the class that declares it, and
:func:`section` names the help panel of a section's options (see :class:`OptionGroup`).

Every generated option defaults to None ("not given"): the command then gets only the
settings the user gave, and the preset or the dataclass fills in the rest. Light: no
torch, so ``vlmagent --help`` stays instant.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import re
import textwrap
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])
C = TypeVar("C", bound=type)


@dataclass(frozen=True)
class CliSpelling:
    """How one field is spelled on the command line (see :func:`cli`)."""

    names: tuple[str, ...] = ()
    invert: bool = False
    flag: bool = False


def cli(*names: str, invert: bool = False, flag: bool = False) -> dict[str, Any]:
    """Field metadata for a field whose option is not plain ``--field-name``.

    ``names``: the option's names (``"--seed", "-s"``). ``invert``: a one-way flag that
    sets the (boolean) field to False (``--no-image`` for ``use_image``). ``flag``: a
    one-way flag that sets it to True (``--trust-remote-code``, no ``--no-`` form).
    """
    return {"cli": CliSpelling(tuple(names), invert, flag)}


def section(title: str) -> Callable[[C], C]:
    """Class decorator: ``title`` names the section of the fields the class itself
    declares (``"rollout"``); an :class:`OptionGroup` whose panel holds ``{section}``
    shows each section's options in a panel of its own."""

    def decorate(cls: C) -> C:
        cls.__cli_section__ = title  # type: ignore[attr-defined]
        return cls

    return decorate


def declaring_class(cls: type, name: str) -> type:
    """The class in ``cls``'s MRO whose own body declares field ``name``."""
    for klass in cls.__mro__:
        if name in inspect.get_annotations(klass):
            return klass
    raise AttributeError(f"{cls.__name__} declares no field {name!r}")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal under each field),
    also of the fields it inherits (read from the class that declares each one)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if inspect.get_annotations(klass):
            docs.update(_own_field_docs(klass))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings in the body of ``cls`` itself."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def help_text(doc: str) -> str:
    """A docstring as one line of CLI help (``x`` -> 'x', rich markup escaped)."""
    from rich.markup import escape

    text = " ".join(doc.split())
    text = re.sub(r"``([^`]+)``", r"'\1'", text)
    return escape(text)


@dataclass(frozen=True)
class OptionGroup:
    """The fields of one config dataclass as options of a command.

    ``name`` is the keyword under which the command receives ``{field: value}`` of the
    options the user gave; ``prefix`` goes before each option name and parameter
    (``cnn`` -> ``--cnn-image-size``); ``exclude`` leaves fields out. ``panel`` is the
    rich help panel of the options; ``{section}`` in it stands for the :func:`section` of
    the class that declares each field (``"PPO: {section}"``: one panel per section).
    """

    name: str
    cls: type
    panel: str | None = None
    prefix: str = ""
    exclude: tuple[str, ...] = ()
    show_default: bool = True

    def fields(self) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(self.cls) if f.name not in self.exclude]

    def panel_of(self, field: str) -> str | None:
        """The help panel of ``field``'s option."""
        if self.panel is None or "{section}" not in self.panel:
            return self.panel
        owner = declaring_class(self.cls, field)
        title = owner.__dict__.get("__cli_section__")
        if title is None:
            raise TypeError(f"panel {self.panel!r}: {owner.__name__}, which declares "
                            f"{self.cls.__name__}.{field}, names no section (@section)")
        return self.panel.replace("{section}", title)

    def param_name(self, field: str) -> str:
        return f"{self.prefix}_{field}" if self.prefix else field

    def parameters(self) -> list[inspect.Parameter]:
        """One keyword-only ``typer.Option`` parameter per field, default None."""
        import typer

        hints = typing.get_type_hints(self.cls)
        docs = field_docs(self.cls)
        params = []
        for f in self.fields():
            spell: CliSpelling = f.metadata.get("cli", CliSpelling())
            base = _base_type(hints[f.name])
            dash = f.name.replace("_", "-")
            if self.prefix:
                dash = f"{self.prefix}-{dash}"
            help_ = help_text(docs.get(f.name, ""))
            default = _field_default(f)
            if self.show_default and default is not None and not (spell.invert or spell.flag):
                help_ += f" (default {default})"
            if spell.invert or spell.flag:
                names = spell.names or (f"--{dash}",)
                annotation: Any = bool
                param_default: Any = False
            else:
                if spell.names:
                    names = spell.names
                elif base is bool:
                    names = (f"--{dash}/--no-{dash}",)
                else:
                    names = (f"--{dash}",)
                annotation = base | None
                param_default = None
            option = typer.Option(*names, help=help_,
                                  rich_help_panel=self.panel_of(f.name))
            params.append(
                inspect.Parameter(
                    self.param_name(f.name),
                    inspect.Parameter.KEYWORD_ONLY,
                    default=param_default,
                    annotation=Annotated[annotation, option],
                )
            )
        return params

    def collect(self, values: dict[str, Any]) -> dict[str, Any]:
        """The given settings among the parsed option ``values`` (popped from it)."""
        given: dict[str, Any] = {}
        for f in self.fields():
            spell: CliSpelling = f.metadata.get("cli", CliSpelling())
            value = values.pop(self.param_name(f.name))
            if spell.invert:
                if value:
                    given[f.name] = False
            elif spell.flag:
                if value:
                    given[f.name] = True
            elif value is not None:
                given[f.name] = value
        return given


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _base_type(hint: Any) -> Any:
    """``float | None`` -> ``float``; other hints unchanged."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def with_options(*groups: OptionGroup) -> Callable[[F], F]:
    """Add the options of ``groups`` to a Typer command.

    The command declares one parameter per group, named as the group (``ppo``, ``vlm``,
    ...), which is not an option: it receives the dict of settings the user gave. The
    generated signature (own options, then each group's) is what Typer reads.
    """

    def decorate(fn: F) -> F:
        sig = inspect.signature(fn, eval_str=True)
        group_names = {g.name for g in groups}
        own = [p for p in sig.parameters.values() if p.name not in group_names]
        extra = [p for g in groups for p in g.parameters()]
        clash = {p.name for p in own} & {p.name for p in extra}
        if clash:
            raise TypeError(f"{fn.__name__}: options declared twice: {sorted(clash)}")

        @functools.wraps(fn)
        def wrapper(**kwargs: Any) -> Any:
            settings = {g.name: g.collect(kwargs) for g in groups}
            return fn(**kwargs, **settings)

        params = own + extra
        wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        del wrapper.__wrapped__  # type: ignore[attr-defined]
        return wrapper  # type: ignore[return-value]

    return decorate


def assignments(pairs: list[str], *classes: type) -> list[dict[str, Any]]:
    """``NAME=VALUE`` strings (the benches' ``--set``) -> one dict of settings per config
    dataclass in ``classes``, each value cast to its field's type (``lora_layers=0`` is the
    int 0, ``detach_value=false`` the bool False). An unknown name, a pair without ``=`` or
    a value of the wrong type is a one-line :class:`~vlmagent.errors.VlmAgentError`."""
    from vlmagent.errors import VlmAgentError

    hints = [typing.get_type_hints(cls) for cls in classes]
    names = [{f.name for f in dataclasses.fields(cls)} for cls in classes]
    out: list[dict[str, Any]] = [{} for _ in classes]
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep:
            raise VlmAgentError(f"--set wants NAME=VALUE, not {pair!r}")
        owner = next((i for i, known in enumerate(names) if name in known), None)
        if owner is None:
            known = ", ".join(c.__name__ for c in classes)
            raise VlmAgentError(f"--set {name}: not a field of {known}")
        hint = hints[owner][name]
        kind = _base_type(hint)
        optional = kind is not hint  # ``float | None``
        try:
            if optional and text.lower() in ("none", "null"):
                value: Any = None
            elif kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value = text.lower() in ("true", "1")
            elif kind in (int, float):
                value = kind(text)
            else:
                value = text
        except ValueError:
            raise VlmAgentError(f"--set {name}={text}: not a {kind.__name__}") from None
        out[owner][name] = value
    return out
