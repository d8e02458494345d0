"""`fgbench report`: figures and one HTML page from results/<profile>/ and the cache (see build.py).

inputs.py finds what the protocols stored, plots.py draws the score figures, page.py writes the
HTML, build.py puts them together; a detector draws its own figures through `Detector.figures`.
"""

from fgbench.report.build import Report, build_report, default_output

__all__ = ["Report", "build_report", "default_output"]
