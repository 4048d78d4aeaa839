"""String stability: a platoon of followers behind one leader, stepped as one batch, and the
measures of how a disturbance grows or fades down the platoon (docs/string-stability.md)."""
