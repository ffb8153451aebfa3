from coordinator.cli.bench import bench

bench()
