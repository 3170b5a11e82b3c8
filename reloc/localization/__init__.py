"""The query pipeline: ``Localizer`` and its named stages (``localize``), verification
against the local map (``localmap``), several maps queried as one (``mapset``), the
entry points that open a map and localize an image file (``entry``), query settings
by name (``settings``) and running many queries in order (``runner``)."""
