//! Built-in simulated systems behind one `System` trait (SYSTEMS.md).
