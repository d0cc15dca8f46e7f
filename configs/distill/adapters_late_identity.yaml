# Table 5's late placement (adapters after the latent and the policy head only) with each adapter starting as the
# identity: at step 0 the model is the student + frozen teacher, and training moves it from there. Not a row of
# the paper. On the study's teacher and data it drove 65.2 DS over three trainings against 41.7 for the default
# initialisation (results/study-pilots/adapters-late-identity)
base: adapters_late.yaml
name: adapters_late_identity
description: "adapters at the late stage (1D features only), each starting as the identity"
adapter: {init: identity}
