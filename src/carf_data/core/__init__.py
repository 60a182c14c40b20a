"""The dataset core every stage stands on: the tables and their columns (``schema``), a dataset on disk
and its ``carf.json`` manifest (``store``), paths kept inside the dataset (``confine``), the folders commands
write outside it, claimed first and replaced only where carf wrote them (``outputs``), the one exception type for
user mistakes (``errors``), the defaults more than one stage shares (``defaults``), how a step sees a camera
frame (``frames``), where each mapped field sits in the state (``state_layout``), the Wilson interval of a
share (``intervals``) and ``carf info`` (``info``).

Reads and writes: any table, through ``store.Dataset`` (atomic parts, a manifest save per stage).
May import: no other package of carf_data.
"""
