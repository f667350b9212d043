"""Mitsuba plugins that are not integrators: the ``dvr`` medium and the ``blinn`` phase function."""
