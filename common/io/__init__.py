"""I/O adapters: Zenoh transport, MCAP logging and its schemas, the real-time loop, TOML config,
systemd notify, plotting and progress bars. They wire clocks, sockets and files to the layers below."""
