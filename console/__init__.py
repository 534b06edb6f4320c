"""The operator console: a web page that shows a loop live and sends it control requests over the bus."""
