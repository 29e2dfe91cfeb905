"""Reports: the HTML report and its figures."""
