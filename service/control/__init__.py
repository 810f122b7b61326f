"""Pure control logic shared by the decision path: the on-off fallback rule,
airflow/power conversion, the occupancy and weather forecasts, the price signal.

numpy only; no database, no web, no torch. Units are in the names.
"""
