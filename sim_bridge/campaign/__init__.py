"""Safety campaigns (issue 15): thousands of generated scenarios run on warm workers (a local
process pool or a Dask distributed cluster), stored one row per scenario in SQLite, summarised by
a report with exact confidence bounds. docs/campaigns.md is the user's guide.

- ``spec``: the strict campaign spec (families as distributions);
- ``generate``: scenario ``index`` of a campaign, a pure function of (spec, index);
- ``store``: the SQLite results store;
- ``runner``: the engines and the resumable run loop;
- ``report``: the markdown/HTML report and the Clopper-Pearson bound;
- ``cli``: ``fts-campaign``.
"""
