"""The names of the estimated interaction matrix's forms, of its depth sources
and of the legacy one-name depth rules (docs/model.md section 2): plain Python,
for the configs and :mod:`jaxservo.ibvs`."""

from __future__ import annotations

#: The forms of the estimated interaction matrix ``L_hat`` (docs/model.md
#: section 2), in index order. ``Z`` are the depths of the depth source,
#: ``Z*`` the desired depths:
#:
#: - ``current``: ``L(s, Z)`` (ViSP's CURRENT when the source is ``true``);
#: - ``desired``: ``L(s*, Z*)`` (ViSP's DESIRED; constant);
#: - ``mean``: ``(L(s, Z) + L(s*, Z*)) / 2`` (ViSP's MEAN);
#: - ``paper``: ``L(s, (Z* + Z) / 2)`` (the paper's rule);
#: - ``constant``: ``L(s(0), Z(0))``, the first frame's ``current`` form, held.
INTERACTION_FORMS = ("current", "desired", "mean", "paper", "constant")
#: Where the depths ``Z`` of ``L_hat`` come from, in index order: ``true`` (the
#: simulator's), ``estimated`` (the depth solver's, the desired depths where it
#: is not valid), ``constant`` (one depth for every point).
DEPTH_SOURCES = ("true", "estimated", "constant")
#: The one-name depth rules of release 0.1 and the ``(interaction,
#: depth_source)`` pair each stands for (docs/model.md section 2). Deprecated:
#: they still work in configs (``depth_rule``) and the Python API (``rule=``)
#: for one release.
LEGACY_RULES = {
    "true": ("current", "true"),
    "current": ("current", "estimated"),
    "desired": ("desired", "estimated"),
    "paper": ("paper", "estimated"),
    "mean": ("mean", "estimated"),
    "constant": ("current", "constant"),
}
#: The legacy rule names, in their old index order (deprecated).
DEPTH_RULES = tuple(LEGACY_RULES)


def rule_pair(rule: str) -> tuple[str, str]:
    """The ``(interaction, depth_source)`` pair of a legacy rule name (:data:`LEGACY_RULES`)."""
    if rule not in LEGACY_RULES:
        raise ValueError(f"depth rule must be one of {DEPTH_RULES}, got {rule!r}")
    return LEGACY_RULES[rule]
