"""The runtimes that carry an experiment's rounds besides decent-vla's own daemons.

One folder per runtime: ``push`` drives the federation for runtimes that push tasks to
sites, ``flower`` and ``nvflare`` adapt it to Flower and NVIDIA FLARE (server app, site
app, records, launch). Nothing in ``server/`` or ``client/`` imports from here.
"""
