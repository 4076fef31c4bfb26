"""The live view of a session (`labkit watch`): a local web page that follows a session file as
its run writes it, read-only, from the file alone.

`follow` reads the file (read-only, SWMR, no file lock, new rows only), `bins` keeps what the
plots show in fixed memory, `plan_view` and `gps_view` turn records into what the page says,
`find` picks the session to follow, `server` serves the page (Starlette + uvicorn, server-sent
events) and `beside` starts a watcher next to a run (`labkit run --watch`).
"""
