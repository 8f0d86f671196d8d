"""Reports: tables in the paper's style (I, III, IV), figures, Markdown/LaTeX/HTML output.

Reports are plain functions of result objects.
"""

from .figures import deflection_panels
from .formats import format_value, to_latex, to_markdown
from .tables import ConditionPrediction, predict_conditions, table1, table3, table4

__all__ = ["ConditionPrediction", "predict_conditions", "table1", "table3", "table4",
           "deflection_panels", "to_markdown", "to_latex", "format_value"]
