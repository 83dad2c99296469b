"""Jobs made of subcommands: ``surfcli scan`` (the engine, and the rus and wound step lists)."""
