"""Every number the paper reports that a d2bc page prints beside its own (the paper's tables, as
printed; SPEC.md quotes them too). One module, so a page never carries a private copy."""

from __future__ import annotations

# Table 4 (Claw): mean distance, full data / 90% data.
CLAW = {
    "MSE-BC": (4.02, 4.25),
    "Diffusion-BC": (0.68, 0.70),
    "Diffusion-2BC (exponential)": (0.63, 0.69),
    "Diffusion-2BC (fixed 0.3)": (0.61, 0.63),
}
# Table S1 (CarRacing; the expert row: its demonstrations): mean, std, % of episodes above 900.
CARRACING = {
    "expert": (930.34, 7.46, None),
    "MSE-BC": (638.79, 105.20, 0.0),
    "Diffusion-BC": (861.35, 48.07, 41.0),
}
# Table 5 (route-conditioned CARLA): epoch, distance mean, std (m), completion mean, std.
ROUTE = {
    "MSE-BC": (200, 1430.05, 580.55, 0.83, 0.26),
    "Diffusion-BC": (300, 1339.85, 150.60, 1.00, 0.00),
    "Diffusion-2BC": (300, 1498.09, 74.81, 1.00, 0.00),
}
# Table 6 (route-free CARLA, simulator units, not metres): Town01 peak mean and min-max, Town02
# best of 5 and its min-max.
FREE = {
    "MSE-BC": (124.945, "identical", 70.563, "identical"),
    "Diffusion-BC": (51.873, "0.907-121.469", 165.717, "7.489-364.232"),
    "Diffusion-2BC": (304.697, "116.741-360.201", 383.963, "150.107-429.379"),
}
# Compute (RTX 3060): minutes per 10 epochs, seconds per 100 inference steps.
COMPUTE = {"MSE-BC": (1, 5), "Diffusion-BC": (10, 32), "Diffusion-2BC": (10, 32)}
