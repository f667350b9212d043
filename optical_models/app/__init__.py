"""The application: command line, scene building, rendering, comparison, benchmark engine and demo."""
