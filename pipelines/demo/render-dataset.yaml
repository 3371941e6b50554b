# render-dataset parameters of the demo pipeline (keys: `binpick render-dataset --print-params`)
objects: [usb_pack]
num_images: 8
min_objects: 10
max_objects: 20
sequence_length: 2
dr_fraction: 0.5
preview_images: 8
