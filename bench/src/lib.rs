//! Benchmarks of reach live in `benches/`; see `bench/README.md`.
