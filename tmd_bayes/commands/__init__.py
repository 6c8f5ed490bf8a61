"""CLI subcommands: one module each, with ``register(subparsers)`` that sets ``func``."""

#: module names under tmd_bayes.commands, in the order ``tmd-bayes --help`` lists them
COMMANDS = ("simulate", "sample", "report", "reproduce", "robust", "grid", "baselines", "integrators", "bench", "compare_samplers",
            "sbc", "study", "calibrate", "calibrate_report", "uncertain", "mtmd_report")
