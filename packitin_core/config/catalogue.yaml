# Object catalogue of PackItIn: the container, the object to pack and the supermarket distractors.
#
# Units: metres, kilograms. Poses are in the world frame, whose origin is the robot base.
# Object entries:
#   shape: box | cylinder
#   size:  box: full extents [x, y, z]; cylinder: [radius, height]
#   friction: sliding friction coefficient (MuJoCo uses the larger of the two in a contact)
#   rgba: colour, each channel in [0, 1]
# The first five distractors are the experiment set (the paper used five supermarket objects);
# the rest are extras for harder scenes (generate_scene(n_objects=6)).

container:
  # An open plastic crate. Inner floor width (x, away from the robot) and length (y), wall height.
  # Tuned with the generator: the five distractors put in and shaken cover 50-67 % of the floor
  # (cans standing or lying); most fills leave no collision-free spot for the carton at all
  # (kept by free_space "none"), and about a third leave a snug one (the default, "reduced":
  # fits, but nowhere with 1 cm of room).
  size: [0.23, 0.27, 0.15]
  wall_thickness: 0.01
  # Objects are inside when their centre is below h_max above the floor (the paper's t_z < h_max);
  # the generator also keeps every object's top below the rim.
  h_max: 0.10
  friction: 0.4
  rgba: [0.55, 0.6, 0.65, 1.0]
  # Centre of the inner floor surface. The floor is as thick as the walls and rests on the z = 0
  # plane of the robot base; x = 0.55 keeps every corner within reach of a Panda holding the
  # carton on a 0.1 m suction tool from above.
  pose:
    pos: [0.55, 0.0, 0.01]
    quat: [1.0, 0.0, 0.0, 0.0]

# The object to pack: a 500 g carton of tomato passata (Tetra Recart-like, 63 x 90 x 105 mm),
# packed upright.
object_to_pack:
  name: passata
  shape: box
  size: [0.063, 0.090, 0.105]
  mass: 0.52
  friction: 0.45
  rgba: [0.2, 0.75, 0.25, 1.0]

distractors:
  - name: tomato_can          # 400 g chopped tomatoes, 73 mm tin
    shape: cylinder
    size: [0.0365, 0.110]
    mass: 0.45
    friction: 0.3
    rgba: [0.85, 0.15, 0.1, 1.0]
  - name: soup_can            # 305 g condensed soup, 66 mm tin
    shape: cylinder
    size: [0.033, 0.100]
    mass: 0.36
    friction: 0.3
    rgba: [0.9, 0.85, 0.8, 1.0]
  - name: tuna_can            # 160 g tuna tin, flat
    shape: cylinder
    size: [0.0425, 0.039]
    mass: 0.19
    friction: 0.3
    rgba: [0.2, 0.4, 0.8, 1.0]
  - name: tea_box             # 40 tea bags
    shape: box
    size: [0.125, 0.075, 0.070]
    mass: 0.13
    friction: 0.45
    rgba: [0.95, 0.75, 0.1, 1.0]
  - name: biscuit_box         # 200 g box of biscuits
    shape: box
    size: [0.160, 0.065, 0.055]
    mass: 0.25
    friction: 0.45
    rgba: [0.55, 0.3, 0.7, 1.0]
  - name: sweetcorn_can       # 198 g sweetcorn, short 73 mm tin (extra)
    shape: cylinder
    size: [0.0365, 0.075]
    mass: 0.26
    friction: 0.3
    rgba: [0.95, 0.9, 0.3, 1.0]
