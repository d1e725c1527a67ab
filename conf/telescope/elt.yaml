# ESO ELT pupil (paper Sec. 2.4): D = 39.3 m, segmented, five 202 mm spiders and one 386 mm
# spider carrying the primary-mirror crane.
name: elt
# Pupil diameter in metres; the pupil grid spans exactly this.
diameter_m: 39.3
# Pupil pixels across the diameter (128 is converged for training; use 256 to validate).
pupil_pixels: 128
# true: ESO segmented pupil with central obscuration; false: a plain circular pupil.
segmented: true
# Width of the five ordinary spider arms, metres.
spider_width_m: 0.202
# true: one arm is the 386 mm crane arm (breaks centro-symmetry); false: six equal arms.
crane_arm: true
# Width of the crane arm, metres.
crane_width_m: 0.386
# Which arm carries the crane: arm k lies at angle 30 + 60 k degrees (the paper does not say).
crane_arm_index: 0
# Supersampling factor for grey pupil edges (hcipy.evaluate_supersampled).
supersampling: 4
# Observing wavelength in metres (METIS N band).
wavelength_m: 11.0e-6
