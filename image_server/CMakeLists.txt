# image_server
