"""`lvmd view`: the site in a browser (issue 14). A zenoh subscriber (`feeds`) fills one
`ViewState`; an HTTP server (`server`, the standard library's) serves the page from
`static/`, a JSON snapshot on /api/state and the live feed on /events (Server-Sent Events),
decimated to a few tens of frames a second whatever the bus's rate."""
