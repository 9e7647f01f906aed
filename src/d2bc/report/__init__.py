"""Reports: tables beside the paper's numbers, and figures."""
