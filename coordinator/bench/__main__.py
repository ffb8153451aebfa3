from coordinator.bench.cli import bench

bench()
