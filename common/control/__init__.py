"""Control laws the actor, the learner and the plant share: the leaky integrator and PO4AO's networks."""
