"""Bus infrastructure: sessions (``session``), bounded inboxes (``inbox``), the thin-service base
(``service``), key expressions (``keys``), the wire schema (``schema``), recordings (``recording``)
and the recorder of a site (``recorder``). Nothing here knows what a stage computes."""
