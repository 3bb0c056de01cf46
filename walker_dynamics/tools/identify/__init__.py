"""identify: fit a walker's parameters to its bags of handle wrenches and measured motion: the command
line (``identify_cli``), the fit (``identify``), the bags' data (``identify_data``), the residuals
(``identify_residuals``) and the report (``identify_report``), on the offline tools' inputs and backends."""
