"""Applications on top of the roles: the local daemon pair (`app.pair`, netns or loopback), `teleop demo`
(`app.commands.demo`) and `teleop experiment` (`app.commands.experiment`; its offline science is master.experiment).
They orchestrate master and slave daemons and the delay injector, so they sit above common/, master/,
slave/ and probe/, which never import them."""
