name: flame
model_path: null   # null: the file the dataset ships (synthetic subjects do)
