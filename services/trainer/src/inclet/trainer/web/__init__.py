"""The trainer's pages under `/ui/`: try an instruction, follow runs as they train, watch a policy act.

Server-rendered Jinja2 templates with htmx and uPlot; their files are fetched into `static/vendor/` at install and
image build time (`vendor.py`) and served by the service itself, so the pages work offline.
"""
