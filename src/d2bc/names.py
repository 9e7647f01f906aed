"""The names the command line's help lists, without importing what they name.

Listing the registered policies and every experiment's presets from the registries imports
torch and every experiment (about 20 s on a loaded 2-core machine) just to print `--help`.
These tuples are the built-in names; tests/test_cli.py checks them against the registries,
so a new policy or preset that is not added here fails the suite rather than the help.
Plugins' policies are listed from their entry points' names, which importlib reads from
package metadata without importing them.
"""

from __future__ import annotations

PLUGIN_GROUP = "d2bc.policies"  # entry points of installed packages that register policies
POLICY_KINDS = ("mse_bc", "diffusion_bc", "diffusion_2bc", "flow_bc", "flow_2bc")
RUN_PRESETS = (
    "carla-free/medium", "carla-free/paper", "carla-free/quick",
    "carla-route/medium", "carla-route/paper", "carla-route/quick",
    "carracing/paper", "carracing/quick", "claw-alpha/paper", "claw-alpha/quick",
    "claw/paper", "claw/quick", "imported/paper", "imported/quick",
)  # fmt: skip
EXPERIMENT_PRESETS = {
    "carla-free": ("paper", "medium", "quick", "quick-ablation", "quick-ablation-core",
                   "quick-flow", "quick-authors-palette", "study", "study-recovery"),
    "carla-route": ("paper", "medium", "quick", "study-pilot", "recovery-quick", "recovery-pilot"),
    "carracing": ("paper", "quick"),
    "claw": ("paper", "quick", "quick-90", "quick-flow"),
    "claw-alpha": ("paper", "quick"),
}  # fmt: skip


def plugin_policy_names() -> tuple[str, ...]:
    """The entry-point names of installed plugin policies (`d2bc.policies` group)."""
    from importlib.metadata import entry_points

    return tuple(sorted(e.name for e in entry_points(group=PLUGIN_GROUP)))
