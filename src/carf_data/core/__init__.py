"""The dataset core every stage stands on: the tables and their columns (``schema``), a dataset on disk
and its ``carf.json`` manifest (``store``), the one exception type for user mistakes (``errors``), the
defaults more than one stage shares (``defaults``), the Wilson interval of a share (``intervals``) and
``carf info`` (``info``).

Reads and writes: any table, through ``store.Dataset`` (atomic parts, a manifest save per stage).
May import: no other package of carf_data.
"""
