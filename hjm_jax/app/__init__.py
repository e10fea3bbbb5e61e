"""The application: the `hjm` command line, batch runs, several processes, the demo, overlays."""
