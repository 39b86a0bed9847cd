"""GraspWorld: shapes, scenes, renderer, labeler and sampler (§2–4 of the spec)."""
