# console service (services/console/config.py: ConsoleConfig); only overrides of the defaults go here.
# Open http://127.0.0.1:8470/ after `drs up` (or `drs console`). Serving beyond this host needs a
# token: --set host=0.0.0.0 --set token_file=/path/to/token (the console refuses to start without
# one; open the page as http://HOST:8470/?token=...).
port: 8470
