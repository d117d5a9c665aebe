"""The options of ``nativemem diag state-bc`` (``tools.diag``) and ``nativemem diag instruction``
(``tools.instruction_use``), in a module of their own so that building the command line imports no torch."""

from __future__ import annotations

def state_bc_arguments(parser) -> None:
    """Add the options of ``nativemem diag state-bc`` to ``parser``."""
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--episodes", type=int, nargs="+", default=[64],
                        help="training demonstrations (seed 0); several numbers: a learning curve on nested sets")
    parser.add_argument("--noise-std", type=float, default=0.05, help="DART noise of the demonstrations")
    parser.add_argument("--orders-per-layout", type=int, default=1, metavar="K",
                        help="ClickButtons: the training demonstrations share each button layout between K orders "
                        "(the task option orders_per_layout; the held-out episodes keep one layout each)")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps per feature set")
    parser.add_argument("--eval-episodes", type=int, default=50, help="held-out episodes (seed 1000)")
    parser.add_argument("--features", nargs="+", default=["memory", "memory-free"],
                        choices=["memory", "timer", "memory-free", "memory-ordered"],
                        help="feature sets to fit (nativemem_rl.tools.diag.FEATURE_SETS)")
    parser.add_argument("--position-noise", type=float, nargs="+", default=[0.0], metavar="MM",
                        help="evaluate each fit with this much noise (mm, std) on the object positions")
    parser.add_argument("--demos", metavar="FILE", help="keep the collected demonstrations in FILE and, on a "
                        "later run, read them from it (of the same task and noise, enough episodes)")
    parser.add_argument("--json", help="write the report here")
    parser.add_argument("--plot", help="write the learning curve (success against demonstrations) here, a PNG")
    parser.add_argument("--no-progress", action="store_true")


def _recorded_rows_arguments(parser, *, policy: str, cache: str, tasks: str, swapped: str) -> None:
    """The options the diagnostics on a cache's recorded rows share: the policy, the cache, the task, how many
    rows, the seed of the rows and of what is swapped in, the report file."""
    parser.add_argument("--policy", required=True, help=f"checkpoint or model folder (e.g. {policy})")
    parser.add_argument("--data", required=True, help=f"dataset cache with episodes of the task (e.g. {cache})")
    parser.add_argument("--task", help=f"only this task's episodes (default: {tasks})")
    parser.add_argument("--rows", type=int, default=256, help="rows drawn from those episodes")
    parser.add_argument("--seed", type=int, default=0, help=f"seed of the rows and of the swapped {swapped}")
    parser.add_argument("--json", help="write the report here")


def instruction_arguments(parser) -> None:
    """Add the options of ``nativemem diag instruction`` to ``parser``."""
    _recorded_rows_arguments(parser, policy="models/nativemem-clickbuttons", cache="runs/cb_conv/cache",
                             tasks="every task with several instructions", swapped="instructions")


def memory_arguments(parser) -> None:
    """Add the options of ``nativemem diag memory`` to ``parser``."""
    _recorded_rows_arguments(parser, policy="models/nativemem-putbackblock, a model with memory",
                             cache="runs/pb_conv/cache", tasks="every task of the cache", swapped="episodes")
    parser.add_argument("--from-step", type=int, default=0,
                        help="draw only rows at this step of their episode or later (e.g. after the cue has gone)")
