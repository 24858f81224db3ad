"""Benchmark campaigns: the experiments behind every figure the README quotes, serially or on Dask.

Not part of the library core: ``import dualgrasp_fg`` does not import this subpackage. The Dask runners need
the ``bench`` extra (``pip install 'dualgrasp_fg[bench]'``); defining, running serially and reporting
campaigns do not.

- :mod:`.campaigns`: what a campaign is (:class:`Campaign`, :func:`campaign`), its trials (simulate,
  reconstruct, evaluate; the speed campaign's timed child process) and the runners (:func:`run_trials`,
  :func:`run_campaign`, :func:`local_client`, :func:`connect`).
- :mod:`.report`: summaries (:func:`summarize`, :func:`format_summary`), files (:func:`write_outputs`) and
  figures (:func:`plot_campaign`).

``python -m dualgrasp_fg.bench --child`` is the speed campaign's fresh process (see :mod:`.__main__`).
"""

from __future__ import annotations

from .campaigns import (
    BENCH_EXTRA,
    CAMPAIGNS,
    METHODS,
    NOISE_PRESETS,
    TIMING_KEYS,
    BenchError,
    Campaign,
    CampaignResult,
    accuracy_trial,
    campaign,
    connect,
    local_client,
    machine_info,
    run_campaign,
    run_trials,
    simulate_trial,
    speed_trial,
    subset,
)
from .report import format_summary, plot_campaign, summarize, write_outputs

__all__ = [
    "BENCH_EXTRA",
    "CAMPAIGNS",
    "METHODS",
    "NOISE_PRESETS",
    "TIMING_KEYS",
    "BenchError",
    "Campaign",
    "CampaignResult",
    "accuracy_trial",
    "campaign",
    "connect",
    "local_client",
    "machine_info",
    "run_campaign",
    "run_trials",
    "simulate_trial",
    "speed_trial",
    "subset",
    "format_summary",
    "plot_campaign",
    "summarize",
    "write_outputs",
]
