"""tiwm.demo: the README main command; starts the parts as processes, imports none of them."""
