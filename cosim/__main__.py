from cosim.cli.launch import entry

entry()
