"""The operator dashboard: read-only aggregates (``views``) and the static page (``static/``).

The page is public static HTML/JS; every piece of data comes from the admin-protected
JSON API, with the token typed into the page, kept in sessionStorage and sent as an
``Authorization`` header (never in a URL). No asset comes from the internet: plotly.js
is served from the installed ``plotly`` package.
"""
