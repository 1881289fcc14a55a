"""The policy server process (`dmil-server`): FastAPI for /adapt, Zenoh for act queries. Built by the server issue."""
